"""``sim``: the embedded default rig — the motor-chain cart of thesis Chapter 5 with static friction.

The *true* plant is ``sim.plant`` (model (5.26)), deliberately separate from ``rig.plant``
(what the controllers believe), so model mismatch can be studied. Between the loop and the plant sit
the rig's real signal chain:

    write(volts) → DAQ (±range_v clamp, dac_bits quantisation) → amplifier (gain, ±max_output_v)
                 → motor force (A4/gain)·V_amp on the cart row → plant + friction (hw._plant)
                 → quadrature encoders (integer counts, floor) → read()

Encoder counts are ``zero + floor(value·resolution + grid_offset [+ noise])``: a quadrature counter
reports the last edge it passed, so a position inside count n reads n; ``grid_offset = 0.5`` turns
that into round-to-nearest. Resolution and zero counts are the rig's (``rig.encoders``), grid
offsets and noise the simulator's (``sim.encoders``). The backend sees those two sections and the tick
period, never the whole configuration.

Clocks: ``simulated`` — the first read after :meth:`configure` returns the sample at t = 0 and each
later read first advances the plant by exactly one period under the command in effect (zero-order
hold); ``host`` — the plant runs in real time from :meth:`configure` and each read or write first
integrates up to the current ``time.monotonic_ns()``.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hw import _plant
from hw.base import CLOCK_HOST, CLOCK_SIMULATED, STATE_ARMED, Sample
from hw.sim_base import (
    _ARMED,
    _FLAGS,
    _ON_BLOCKS,
    _SATURATED,
    _STUCK,
    MAX_PERIOD_S,
    MAX_STEPS_PER_TICK,
    SimBackend,
)
from hw.sim_config import SimConfig
from labd.core.errors import ConfigError, HardwareError
from rigs.cart.model import CartPendulumModel, CartPendulumParams
from rigs.cart.sensors import EncoderScale
from rigs.config import RigConfig

_kernel_load_s: float | None = None


def warm_up_kernel() -> float:
    """Compile or load the numba kernel once per process; returns the seconds the first call took."""
    global _kernel_load_s
    if _kernel_load_s is None:
        _kernel_load_s = _plant.warm_up()
    return _kernel_load_s


class CartSimBackend(SimBackend):
    """The carts on their numba kernel (model (5.26), friction, encoders: hw._plant)."""

    def __init__(self, rig: RigConfig, sim: SimConfig, plant: Any | None = None, *, period_s: float) -> None:
        """The simulator of rig ``rig`` (its blocks say what the sensors are) with its own ``[sim]``
        section; ``plant`` replaces the true plant built from ``sim.plant`` (a rig model instance).
        """
        super().__init__(rig, sim, plant, period_s=period_s)
        plant = self.plant
        self._params: CartPendulumParams = plant.params  # the true plant's (5.26), built once by the rig
        self.model = CartPendulumModel(self._params)
        for d in sim.disturbances:
            if d.axis != "x":
                raise ConfigError(
                    f"sim.disturbances: axis {d.axis!r}: the cart's simulator takes a force on its cart "
                    "row only (axis 'x', newtons)"
                )
        # (start ns, end ns, newtons) on the cart row
        self._pushes = [(round(d.start_s * 1e9), round(d.end_s * 1e9), d.value) for d in sim.disturbances]
        self.encoder_scale = EncoderScale.from_config(rig.encoders)
        self._force_input = plant.inputs[0].unit != "V"
        coupling = self._params.half_ml**2
        inertia_product = self._params.cart_mass_kg * self._params.pendulum_inertia_kgm2
        if inertia_product <= coupling:
            # det M(q) = (A1 + A2)·J − (m_p l/2)² cos²θ must stay > 0 at θ = 0 for (5.26) to be solvable
            raise ConfigError(
                f"sim.plant: (a1_kg + a2_kg)·J = {inertia_product:.6g} must exceed (m_p·l/2)² = "
                f"{coupling:.6g} (kg²·m²): the mass matrix is not positive definite"
            )
        self._a4_n_per_v = self._params.a4_n_per_v  # per DAQ volt (A4 includes the amplifier gain)

        # encoders
        self._cart_counts_per_m = rig.encoders.cart_counts_per_m
        self._pend_counts_per_rad = rig.encoders.pendulum_counts_per_rev / (2.0 * math.pi)
        self._cart_zero = rig.encoders.cart_zero_counts
        self._pend_zero = rig.encoders.pendulum_zero_counts
        self._cart_grid = sim.encoders.cart_offset_counts
        self._pend_grid = sim.encoders.pendulum_offset_counts
        self._noise_std = sim.encoders.noise_counts_std
        self._rng = np.random.default_rng(sim.encoders.seed)

        # preallocated kernel state
        self._p = np.zeros(_plant.N_PARAMS)
        self._y = np.zeros(4)
        self._mode = _plant.MODE_FREE
        self._friction_on = sim.friction.enabled
        f = sim.friction
        self._p[_plant.P_HALF_ML] = self._params.half_ml
        self._p[_plant.P_GRAVITY] = self._params.gravity_mps2
        self._p[_plant.P_INERTIA] = self._params.pendulum_inertia_kgm2
        self._p[_plant.P_INV_INERTIA] = 1.0 / self._params.pendulum_inertia_kgm2
        self._p[_plant.P_A3] = self._params.a3_ns_per_m
        self._p[_plant.P_FC_POS] = f.coulomb_pos_n
        self._p[_plant.P_FC_NEG] = f.coulomb_neg_n
        self._p[_plant.P_FS_POS] = f.static_pos_n
        self._p[_plant.P_FS_NEG] = f.static_neg_n
        self._p[_plant.P_VS] = f.stribeck_velocity_mps
        self._p[_plant.P_BAND] = f.stick_band_mps
        self._p[_plant.P_FRICTION] = 1.0 if f.enabled else 0.0

        # output chain state: what the last write asked for, and what drives the plant now
        self._external_force_n = 0.0
        self._pending: tuple[float, float, float] | None = None  # simulated clock, delay 1
        self._scheduled: collections.deque[tuple[int, tuple[float, float, float]]] = collections.deque()

        self._status_bits = 0

        warm_up_kernel()
        self._configure(self.period_s, sim.on_blocks)
        self.on_blocks = sim.on_blocks

    def _check_configure(self, period_s: float, on_blocks: bool) -> None:
        if not (math.isfinite(period_s) and period_s <= MAX_PERIOD_S):
            raise ConfigError(f"sim: period_s {period_s!r} is not <= {MAX_PERIOD_S:g} (seconds)")
        if on_blocks and self._params.a2_kg <= 0:
            raise ConfigError(
                f"sim: on-blocks mode needs sim.plant.a2_kg > 0 (kg); it is {self._params.a2_kg}"
            )

    def _configure(self, period_s: float, on_blocks: bool) -> None:
        self._check_configure(period_s, on_blocks)
        self._p[_plant.P_ON_BLOCKS] = 1.0 if on_blocks else 0.0
        self._status_bits = _ON_BLOCKS if on_blocks else 0
        # (5.27): on blocks the cart is lifted and only the drive inertia A2 moves with x
        self._p[_plant.P_M11] = self._params.a2_kg if on_blocks else self._params.cart_mass_kg
        self._p[_plant.P_INV_M11] = 1.0 / self._p[_plant.P_M11]
        steps = period_s / self._internal_step_s
        if not steps <= MAX_STEPS_PER_TICK:  # 1e-300 s would overflow the integrator's step count
            raise ConfigError(
                f"sim.internal_step_s: {self._internal_step_s!r} s splits a tick of {period_s:g} s into "
                f"{steps:.3g} RK4 steps; at most {MAX_STEPS_PER_TICK} are allowed (a longer step, seconds)"
            )
        self._n_sub = max(1, math.ceil(steps - 1e-9))
        init = self.sim.initial
        self._y[:] = (
            init.cart_position_m,
            init.pendulum_angle_rad,
            init.cart_velocity_mps,
            0.0 if on_blocks else init.pendulum_rate_radps,
        )
        self._mode = _plant.initial_mode(float(self._y[2]), self._friction_on)
        self._rng = np.random.default_rng(self.sim.encoders.seed)
        self._pending = None
        self._scheduled.clear()
        self._last_write_saturated = False
        self._external_force_n = 0.0
        self._set_output(0.0, 0.0, 0.0)
        self._k = 0
        self._seq = 0
        self._first_read = True
        self._plant_ns = 0
        self._t0_ns = time.monotonic_ns()
        self._period_ns_exact = period_s * 1e9

    def _zero_output(self) -> None:
        """0 V at once, transport delay or not: a delayed command must not arrive after this."""
        self._pending = None
        self._scheduled.clear()
        self._set_output(0.0, 0.0, 0.0)

    def _read(self) -> Sample:
        if self._clock is CLOCK_SIMULATED:
            if self._first_read:
                self._first_read = False
            else:
                if self._pushes:
                    self._apply_disturbance(round(self._k * self._period_ns_exact))
                self._mode = _plant.advance(self._y, self._p, self._mode, self.period_s, self._n_sub)
                self._k += 1
                if self._pending is not None:
                    self._set_output(*self._pending)
                    self._pending = None
            t_ns = round(self._k * self._period_ns_exact)
        else:
            t_ns = time.monotonic_ns() - self._t0_ns
            self._advance_to(t_ns)
        return self._sample(t_ns)

    def _write(self, command: Sequence[float]) -> None:
        try:
            v = float(command[0])
        except (TypeError, ValueError, IndexError) as err:
            self._zero_output()
            raise HardwareError(
                f"sim: write({command!r}) is not a number of volts; output set to 0 V"
            ) from err
        if not math.isfinite(v):
            self._zero_output()
            raise HardwareError(f"sim: write({v!r}) is not a finite voltage; output set to 0 V")
        if self._force_input:
            daq, amp, force, saturated = v, v, self._a4_n_per_v * v, False  # Chapter 3: newtons
        else:
            daq, amp, force, saturated = self._signal_chain(v)
        self._last_write_saturated = saturated
        if self._clock is CLOCK_HOST:
            now_ns = time.monotonic_ns() - self._t0_ns
            self._advance_to(now_ns)
            if self._delay_ticks:
                self._scheduled.append((now_ns + round(self._period_ns_exact), (daq, amp, force)))
                return
        elif self._delay_ticks:
            self._pending = (daq, amp, force)
            return
        self._set_output(daq, amp, force)

    def _close(self) -> None:
        self._zero_output()

    def _set_output(self, daq: float, amp: float, force: float) -> None:
        self._applied_daq_v = daq
        self._applied_amp_v = amp
        self._applied_force_n = force
        self._p[_plant.P_FORCE] = force + self._external_force_n

    # --- time ---------------------------------------------------------------------------------------
    def _advance_to(self, t_ns: int) -> None:
        """Host clock: integrate the plant up to ``t_ns`` (ns since configure), delayed writes included."""
        while self._scheduled and self._scheduled[0][0] <= t_ns:
            due_ns, out = self._scheduled.popleft()
            self._advance_ns(due_ns)
            self._set_output(*out)
        self._advance_ns(t_ns)

    def _apply_disturbance(self, t_ns: int) -> None:
        """``sim.disturbances`` on the cart row at t_ns (held over the step that starts there)."""
        d = sum(v for start, end, v in self._pushes if start <= t_ns < end)
        self._p[_plant.P_FORCE] = self._applied_force_n + self._external_force_n + d

    def _advance_ns(self, t_ns: int) -> None:
        dt_ns = t_ns - self._plant_ns
        if dt_ns <= 0:
            return
        if self._pushes:
            self._apply_disturbance(self._plant_ns)
        dt_s = dt_ns * 1e-9
        n = max(1, math.ceil(dt_s / self._internal_step_s - 1e-9))
        self._mode = _plant.advance(self._y, self._p, self._mode, dt_s, n)
        self._plant_ns = t_ns

    # --- encoders -----------------------------------------------------------------------------------
    def _sample(self, t_ns: int) -> Sample:
        x, th, _, _ = self._y.tolist()  # one call instead of two numpy scalar reads
        cart = x * self._cart_counts_per_m + self._cart_grid
        pend = th * self._pend_counts_per_rad + self._pend_grid
        if not (math.isfinite(cart) and math.isfinite(pend)):
            raise HardwareError(f"sim: the simulated plant diverged (state {self._y.tolist()})")
        if self._noise_std > 0.0:
            noise = self._rng.normal(0.0, self._noise_std, 2)
            cart += noise[0]
            pend += noise[1]
        bits = self._status_bits
        if self._state is STATE_ARMED:
            bits |= _ARMED
        if self._last_write_saturated:
            bits |= _SATURATED
        if self._mode == _plant.MODE_STUCK:
            bits |= _STUCK
        seq = self._seq
        self._seq = seq + 1
        counts = (self._cart_zero + math.floor(cart), self._pend_zero + math.floor(pend))
        # with a schedule, the push on the cart row from this instant on (the run's x_disturbance_n)
        sim = (sum(v for start, end, v in self._pushes if start <= t_ns < end),) if self._pushes else None
        if self._exact:
            return Sample(t_ns, seq, counts, _FLAGS[bits], tuple(self._y.tolist()), sim)
        return Sample(t_ns, seq, counts, _FLAGS[bits], None, sim)

    # --- inspection for tests and tools (the loop never uses these) ----------------------------------
    @property
    def true_state(self) -> NDArray[np.float64]:
        """The plant's true state (x m, θ rad from upright, ẋ m/s, θ̇ rad/s), a copy."""
        return self._y.copy()

    def set_state(self, state: ArrayLike) -> None:
        """Put the plant in a state (x, θ, ẋ, θ̇); a cart at rest starts stuck when friction is on."""
        arr = np.asarray(state, dtype=float)
        if arr.shape != (4,) or not np.all(np.isfinite(arr)):
            raise ConfigError(f"sim: set_state needs 4 finite numbers (x, θ, ẋ, θ̇), got {state!r}")
        self._y[:] = arr
        if self._p[_plant.P_ON_BLOCKS] != 0.0:
            self._y[3] = 0.0  # the pendulum is locked
        self._mode = _plant.initial_mode(float(self._y[2]), self._friction_on)

    @property
    def stuck(self) -> bool:
        """Whether static friction holds the cart at rest."""
        return self._mode == _plant.MODE_STUCK

    @property
    def friction_mode(self) -> int:
        """-1 sliding backward, 0 stuck, +1 sliding forward, 2 friction disabled."""
        return self._mode

    @property
    def external_force_n(self) -> float:
        """An extra force on the cart row (a push, a test load), N; held until changed or configure()."""
        return self._external_force_n

    @external_force_n.setter
    def external_force_n(self, force_n: float) -> None:
        f = float(force_n)
        if not math.isfinite(f):
            raise ConfigError(f"sim: external_force_n {force_n!r} is not a finite force (newtons)")
        self._external_force_n = f
        self._p[_plant.P_FORCE] = self._applied_force_n + f

    @property
    def holding_force_n(self) -> float:
        """The force static friction must supply to hold the cart at rest in the present state, N."""
        return float(_plant.holding_force_n(float(self._y[1]), float(self._y[3]), self._p))

    def energy_j(self) -> float:
        """Total mechanical energy of the true plant (5.26) now, J."""
        return self.model.energy_j(self._y)
