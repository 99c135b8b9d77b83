"""ControlPipeline: encoders → observer → trajectory → law → anti-stiction, one tick at a time.

The loop (``labd.loop``), the closed-loop simulation (``controllers.closed_loop``) and replay all
drive the control chain through this one class. It is pure and deterministic: no clocks, no I/O, no
globals; ``record`` is a preallocated list in ``logs.record.CONTROL_FIELDS`` order, overwritten each
tick, so the same inputs give bit-identical records (``labd replay --rerun`` relies on it).

Per tick the loop calls ``observe(cart_counts, pendulum_counts, prev_applied_volts)`` and then
``control(t_s) -> volts_cmd``. The observer is driven by the previous tick's applied voltage minus
the previous tick's feed-forward (docs/thesis.md); the command is the law plus the feed-forward, unclamped
(the loop clamps). Any singularity, non-finite value or runaway raises ControllerFault.
"""

from __future__ import annotations

import math
from pathlib import Path

from controllers.antistiction import FrictionFeedForward
from controllers.base import (
    I_DDX_D,
    I_DTHETA_HAT,
    I_DX_D,
    I_DX_HAT,
    I_THETA,
    I_THETA_HAT,
    I_VOLTS_CMD,
    I_VOLTS_FF,
    I_VOLTS_LAW,
    I_X,
    I_X_D,
    I_X_HAT,
    Controller,
)
from controllers.dla_cart import CartDla
from controllers.linear import LinearFeedback, LqrFeedback
from controllers.model import CartPendulumModel, CartPendulumParams
from controllers.observer import LuenbergerObserver
from controllers.trajectory import Trajectory, trajectory_from_config, validate_trajectory
from hw.encoders import EncoderScale
from labd.config import LabConfig
from labd.errors import ConfigError, ControllerFault
from logs.record import CONTROL_FIELDS

CONTROLLER_KINDS = ("dla", "linear", "lqr")


def build_controller(config: LabConfig, kind: str, period_s: float) -> Controller:
    """The configured law ``kind`` ("dla", "linear", "lqr") for the rig model of ``config``."""
    plant = config.rig.plant
    params = CartPendulumParams.from_config(plant)
    if kind == "dla":
        dla = config.controller.dla
        if dla.beta >= 0:
            raise ConfigError(f"controller.dla.beta = {dla.beta} must be < 0 (1/s)")
        return CartDla(params, dla)
    if kind == "linear":
        return LinearFeedback(config.controller.linear.gains)
    if kind == "lqr":
        lq = config.controller.lqr
        return LqrFeedback(CartPendulumModel(params), lq.q_diag, lq.r, period_s)
    raise ConfigError(f"unknown controller {kind!r}: choose one of {', '.join(CONTROLLER_KINDS)}")


class ControlPipeline:
    """Observer + trajectory + control law + anti-stiction for one run."""

    def __init__(
        self,
        config: LabConfig,
        law: Controller,
        observer: LuenbergerObserver,
        trajectory: Trajectory,
        feedforward: FrictionFeedForward | None,
    ) -> None:
        self.config = config
        self.period_s = 1.0 / config.loop.rate_hz
        self.law = law
        self.observer = observer
        self.trajectory = trajectory
        self.feedforward = feedforward
        self.encoders = EncoderScale.from_config(config.rig.encoders)
        self.use_estimated_positions = config.observer.use_estimated_positions
        self.runaway_volts = config.controller.runaway_factor * config.safety.max_volts
        # a command beyond the limit for more than this many consecutive ticks is a runaway
        self.runaway_ticks = int(config.controller.runaway_s * config.loop.rate_hz)
        self.record: list[float] = [0.0] * len(CONTROL_FIELDS)
        self.reset()

    @classmethod
    def from_config(
        cls,
        config: LabConfig,
        *,
        controller: str | None = None,
        antistiction: bool | None = None,
        base_dir: Path | None = None,
    ) -> ControlPipeline:
        """Build and validate everything before anything runs (ConfigError / TrajectoryError)."""
        period_s = 1.0 / config.loop.rate_hz
        kind = controller if controller is not None else config.controller.kind
        law = build_controller(config, kind, period_s)
        model = CartPendulumModel.from_config(config.rig.plant)
        observer = LuenbergerObserver(model, config.observer.poles, period_s)
        trajectory = trajectory_from_config(config.trajectory, base_dir)
        validate_trajectory(trajectory, config.rig.limits)
        use_ff = config.antistiction.enabled if antistiction is None else antistiction
        ff = FrictionFeedForward(config.antistiction, config.rig.plant.a4_n_per_v) if use_ff else None
        return cls(config, law, observer, trajectory, ff)

    @property
    def controller_name(self) -> str:
        return self.law.name

    @property
    def antistiction(self) -> bool:
        return self.feedforward is not None

    def reset(self) -> None:
        """Controller and observer state back to initial; the record to zeros."""
        self.law.reset()
        self.observer.reset()
        self._prev_ff = 0.0
        self._beyond = 0
        rec = self.record
        for i in range(len(rec)):
            rec[i] = 0.0

    def observe(self, cart_counts: int, pendulum_counts: int, prev_applied_volts: float) -> None:
        """Counts → SI, then the observer step driven by the previous applied volts minus its V_ff."""
        enc = self.encoders
        x = enc.cart_position_m(cart_counts)
        th = enc.pendulum_angle_rad(pendulum_counts)
        est = self.observer.update(x, th, prev_applied_volts - self._prev_ff)
        rec = self.record
        rec[I_X] = x
        rec[I_THETA] = th
        rec[I_X_HAT] = est[0]
        rec[I_THETA_HAT] = est[1]
        rec[I_DX_HAT] = est[2]
        rec[I_DTHETA_HAT] = est[3]

    def observe_state(
        self,
        cart_position_m: float,
        pendulum_angle_rad: float,
        cart_velocity_mps: float,
        pendulum_rate_radps: float,
    ) -> None:
        """Exact-state mode (studies of the law alone): the state is taken as measured and estimated."""
        rec = self.record
        rec[I_X] = rec[I_X_HAT] = cart_position_m
        rec[I_THETA] = rec[I_THETA_HAT] = pendulum_angle_rad
        rec[I_DX_HAT] = cart_velocity_mps
        rec[I_DTHETA_HAT] = pendulum_rate_radps
        self.observer.initialize(
            (cart_position_m, pendulum_angle_rad, cart_velocity_mps, pendulum_rate_radps)
        )

    def control(self, t_s: float) -> float:
        """volts_cmd = law + anti-stiction at time t_s (unclamped). Raises ControllerFault."""
        rec = self.record
        xd, dxd, ddxd = self.trajectory.sample(t_s)
        rec[I_X_D] = xd
        rec[I_DX_D] = dxd
        rec[I_DDX_D] = ddxd
        if self.use_estimated_positions:
            x, th = rec[I_X_HAT], rec[I_THETA_HAT]
        else:
            x, th = rec[I_X], rec[I_THETA]
        v_hat = rec[I_DX_HAT]
        volts_law = self.law.command(x, th, v_hat, rec[I_DTHETA_HAT], xd, dxd, ddxd, self.period_s, rec)
        if not math.isfinite(volts_law):
            raise ControllerFault(f"{self.law.name}: the command is not finite ({volts_law!r})")
        if abs(volts_law) > self.runaway_volts:
            self._beyond += 1
            if self._beyond > self.runaway_ticks:
                raise ControllerFault(
                    f"{self.law.name}: command {volts_law:.4g} V ran away: beyond ±{self.runaway_volts:g} V "
                    f"(runaway_factor × safety.max_volts) for {self._beyond} ticks, t = {t_s:.4f} s"
                )
        else:
            self._beyond = 0
        ff = self.feedforward.volts(v_hat) if self.feedforward is not None else 0.0
        self._prev_ff = ff
        cmd = volts_law + ff
        rec[I_VOLTS_LAW] = volts_law
        rec[I_VOLTS_FF] = ff
        rec[I_VOLTS_CMD] = cmd
        return cmd
