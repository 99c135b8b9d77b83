"""A plain closed-loop simulation: SimBackend on the simulated clock + ControlPipeline + voltage clamp.

The seed of the loop's fast mode, and what the controller tests and ``make bench`` run. Each tick:
read the encoders, ``observe`` (driven by the previous applied voltage), ``control``, clamp to
±``safety.max_volts``, write. A ControllerFault ends the run at 0 V and is reported in the result
(``fault``), not raised, so that studies can count failures.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controllers.base import FIELD_INDEX
from controllers.pipeline import ControlPipeline
from labd.config import LabConfig
from labd.errors import ControllerFault
from logs.record import CONTROL_FIELDS

FloatArray = np.ndarray


@dataclass
class ClosedLoopResult:
    """Per-tick arrays of one run and its summary figures (SI units, volts)."""

    controller: str
    antistiction: bool
    rate_hz: float
    t_s: FloatArray  # tick times
    true_state: FloatArray  # (N, 4): x, θ, ẋ, θ̇ of the simulated plant at each sample
    records: FloatArray  # (N, len(CONTROL_FIELDS)) the pipeline's record per tick
    volts_applied: FloatArray  # after the clamp
    fault: str | None = None  # the ControllerFault message if the run ended in one
    fault_t_s: float | None = None
    summary: dict[str, float] = field(default_factory=dict)

    def field(self, name: str) -> FloatArray:
        """One CONTROL_FIELDS column (e.g. ``"kd11"``)."""
        return self.records[:, FIELD_INDEX[name]]

    @property
    def x_m(self) -> FloatArray:
        return self.true_state[:, 0]

    @property
    def theta_rad(self) -> FloatArray:
        return self.true_state[:, 1]

    @property
    def x_d_m(self) -> FloatArray:
        return self.field("x_d_m")

    @property
    def tracking_error_m(self) -> FloatArray:
        return self.x_m - self.x_d_m

    @property
    def rms_error_m(self) -> float:
        return self.summary["rms_error_m"]

    @property
    def max_abs_theta_rad(self) -> float:
        return self.summary["max_abs_theta_rad"]

    @property
    def max_abs_volts(self) -> float:
        return self.summary["max_abs_volts"]

    def plot(self, path: str | Path, title: str | None = None) -> Path:
        """A PNG of the run: x and x_d, θ and θ_d, volts (law, feed-forward, applied), K_D."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        out = Path(path)
        fig, ax = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
        t = self.t_s
        ax[0].plot(t, self.x_m * 1e3, label="x")
        ax[0].plot(t, self.x_d_m * 1e3, "--", label="x_d")
        ax[0].set_ylabel("cart (mm)")
        ax[1].plot(t, self.theta_rad * 1e3, label="θ")
        ax[1].plot(t, self.field("theta_d_rad") * 1e3, "--", label="θ_d")
        ax[1].set_ylabel("pendulum (mrad)")
        ax[2].plot(t, self.volts_applied, label="applied")
        ax[2].plot(t, self.field("volts_law"), lw=0.8, label="law")
        ax[2].plot(t, self.field("volts_antistiction"), lw=0.8, label="anti-stiction")
        ax[2].set_ylabel("command (V)")
        for name in ("kd11", "kd12", "kd22"):
            ax[3].plot(t, self.field(name), label=name)
        ax[3].set_ylabel("K_D")
        ax[3].set_xlabel("t (s)")
        for a in ax:
            a.legend(loc="upper right", fontsize=8)
            a.grid(alpha=0.3)
        s = self.summary
        head = (
            title
            or f"{self.controller}{' + anti-stiction' if self.antistiction else ''} @ {self.rate_hz:g} Hz"
        )
        fig.suptitle(
            f"{head}: RMS {s['rms_error_m'] * 1e3:.2f} mm, max|θ| {s['max_abs_theta_rad'] * 1e3:.1f} mrad, "
            f"max|V| {s['max_abs_volts']:.2f} V"
            + (f" — fault at {self.fault_t_s:.3f} s" if self.fault else "")
        )
        fig.tight_layout()
        fig.savefig(out, dpi=90)
        plt.close(fig)
        return out

    @property
    def diverged(self) -> bool:
        """Faulted, or left the rig's travel (the cart ran away)."""
        return self.fault is not None or self.summary["max_abs_x_m"] > self.summary["travel_m"]


def _summarise(res: ClosedLoopResult, travel_m: float) -> None:
    e = res.tracking_error_m
    n = len(e)
    res.summary = {
        "ticks": float(n),
        "duration_s": float(res.t_s[-1] + 1.0 / res.rate_hz) if n else 0.0,
        "rms_error_m": float(np.sqrt(np.mean(e * e))) if n else math.nan,
        "max_abs_error_m": float(np.max(np.abs(e))) if n else math.nan,
        "max_abs_theta_rad": float(np.max(np.abs(res.theta_rad))) if n else math.nan,
        "max_abs_volts": float(np.max(np.abs(res.volts_applied))) if n else math.nan,
        "max_abs_x_m": float(np.max(np.abs(res.x_m))) if n else math.nan,
        "travel_m": travel_m,
    }


def simulate(
    config: LabConfig,
    *,
    duration_s: float | None = None,
    controller: str | None = None,
    antistiction: bool | None = None,
    rate_hz: float | None = None,
    exact_states: bool = False,
    initial_state: Sequence[float] | None = None,
    overrides: Sequence[str] = (),
    on_tick: Callable[[int, int], None] | None = None,
) -> ClosedLoopResult:
    """Run the configured rig in closed loop on the simulated clock and return its arrays.

    ``exact_states`` feeds the law the plant's true state (no observer, no quantisation): the law
    alone. ``initial_state`` (x, θ, ẋ, θ̇) overrides ``sim.initial``; ``on_tick(k, n)`` reports progress.
    """
    from hw.sim import SimBackend  # the simulator pulls in numba; import only when simulating

    cfg = config.model_copy(deep=True)
    if rate_hz is not None:
        cfg.loop.rate_hz = rate_hz
    if overrides:
        from labd.config import apply_override, validate_config

        raw = cfg.to_toml_dict()
        for item in overrides:
            apply_override(raw, item)
        cfg = validate_config(raw)
    cfg.sim.clock = "simulated"
    duration = cfg.loop.duration_s if duration_s is None else duration_s
    pipe = ControlPipeline.from_config(cfg, controller=controller, antistiction=antistiction)
    period = pipe.period_s
    n = max(1, round(duration / period))
    vmax = cfg.safety.max_volts
    backend = SimBackend(cfg)
    t_s = np.arange(n) * period
    states = np.zeros((n, 4))
    records = np.zeros((n, len(CONTROL_FIELDS)))
    applied = np.zeros(n)
    fault: str | None = None
    fault_t: float | None = None
    done = n
    try:
        backend.configure(period_s=period)
        if initial_state is not None:
            backend.set_state(initial_state)
        backend.arm()
        prev = 0.0
        rec = pipe.record
        report_every = max(1, n // 100)
        for k in range(n):
            sample = backend.read()
            y = backend.true_state
            states[k] = y
            try:
                if exact_states:
                    pipe.observe_state(float(y[0]), float(y[1]), float(y[2]), float(y[3]))
                else:
                    pipe.observe(sample.cart_counts, sample.pendulum_counts, prev)
                cmd = pipe.control(k * period)
            except ControllerFault as err:
                backend.write(0.0)
                records[k] = rec
                fault, fault_t, done = str(err), k * period, k + 1
                break
            v = vmax if cmd > vmax else (-vmax if cmd < -vmax else cmd)
            backend.write(v)
            prev = v
            applied[k] = v
            records[k] = rec
            if on_tick is not None and k % report_every == 0:
                on_tick(k, n)
    finally:
        backend.close()
    res = ClosedLoopResult(
        controller=pipe.controller_name,
        antistiction=pipe.antistiction,
        rate_hz=cfg.loop.rate_hz,
        t_s=t_s[:done],
        true_state=states[:done],
        records=records[:done],
        volts_applied=applied[:done],
        fault=fault,
        fault_t_s=fault_t,
    )
    _summarise(res, cfg.rig.limits.travel_m)
    return res
