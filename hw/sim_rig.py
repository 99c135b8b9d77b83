"""``sim`` for any rig model other than the carts: the same backend, clocks and signal chain, a generic plant.

The plant is :class:`hw.rigid_plant.RigidPlant` on the rig's (2.1). Inputs in DAQ volts go through the
DAQ and amplifier chain of :class:`hw.sim.SimBackend`; force and torque inputs are ideal (``u`` is the
generalised force divided by b). Sensors are the rig's linear scales (encoders count without bound,
analog channels clip at their full scale), with the simulator's grid offset per sensor
(``sim.encoders.<sensor>_offset_counts``) and seeded noise. ``sim.disturbances`` adds generalised
forces per axis over time windows (a push on the rolling wheel). Each sample carries what only the
simulator knows (``Sample.sim``, the run's ``rigs.schema.sim_fields``): the rig's auxiliary states (the
wheel's contact point, integrated with the plant) and the disturbance each scheduled axis gets from the
sample's instant on.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.model_kernels import kernels_for
from hw.base import CLOCK_HOST, CLOCK_SIMULATED, STATE_ARMED, Sample
from hw.rigid_plant import MODE_FREE, MODE_STUCK, RigidPlant
from hw.sim_base import _ARMED, _FLAGS, _SATURATED, _STUCK, MAX_PERIOD_S, SimBackend
from hw.sim_config import SimConfig
from labd.core.errors import ConfigError, HardwareError
from rigs.config import RigConfig
from rigs.schema import disturbed_axes


class RigSimBackend(SimBackend):
    """The simulated rig for rigs without a kernel of their own (ball and beam, rolling wheel, plugins)."""

    supports_on_blocks = False

    def __init__(
        self,
        rig: RigConfig,
        sim: SimConfig,
        plant: Any | None = None,
        *,
        period_s: float,
        compiled: bool = True,
    ) -> None:
        super().__init__(rig, sim, plant, period_s=period_s)
        plant = self.plant
        self.model = plant
        self._n_aux = len(plant.auxiliary)
        model = ("mass_matrix", "accelerations", "auxiliary_rates")
        kernels = kernels_for(plant, model) if compiled else None
        self._gen = RigidPlant(plant, sim.friction, self._n_aux, kernels)
        self._y = np.zeros(2 * plant.n + self._n_aux)  # (q, q̇, auxiliary states)
        self._volts_input = plant.inputs[0].unit == "V"
        self._gain = float(plant.input_gain)
        self._scales = plant.sensor_scales(getattr(rig, type(plant).sensors_key))
        self._sensor_axes = [plant.axis_index(s.axis) for s in plant.sensors]
        self._grids = [float(getattr(sim.encoders, f"{s.name}_offset_counts", 0.0)) for s in plant.sensors]
        self._channels = [
            (scale.counts, axis, grid)
            for scale, axis, grid in zip(self._scales, self._sensor_axes, self._grids, strict=True)
        ]
        self._noise_std = float(sim.encoders.noise_counts_std)
        self._rng = np.random.default_rng(sim.encoders.seed)
        self._a4_n_per_v = self._gain  # the DAQ chain of a volts input (SimBackend._signal_chain)
        self._disturbances = [
            (plant.axis_index(d.axis), round(d.start_s * 1e9), round(d.end_s * 1e9), float(d.value))
            for d in getattr(sim, "disturbances", ())
        ]
        self._pushed_axes = disturbed_axes(plant, [d.axis for d in getattr(sim, "disturbances", ())])
        self._reports = bool(self._n_aux or self._pushed_axes)
        self._m = plant.m
        self._forces = [0.0] * plant.m  # generalised forces of the inputs now
        self._pending_forces: list[float] | None = None
        self._scheduled_forces: collections.deque[tuple[int, list[float]]] = collections.deque()
        self._external = np.zeros(plant.n)
        self._configure(self.period_s, False)

    # --- Backend hooks --------------------------------------------------------------------------------
    def _check_configure(self, period_s: float, on_blocks: bool) -> None:
        if not (math.isfinite(period_s) and period_s <= MAX_PERIOD_S):
            raise ConfigError(f"sim: period_s {period_s!r} is not <= {MAX_PERIOD_S:g} (seconds)")

    def _configure(self, period_s: float, on_blocks: bool) -> None:
        self._check_configure(period_s, on_blocks)
        self._n_sub = max(1, math.ceil(period_s / self._internal_step_s - 1e-9))
        init = self.sim.initial
        self._y[:] = [float(v) for v in init.model_dump().values()]
        self._gen.reset_mode(self._y)
        self._rng = np.random.default_rng(self.sim.encoders.seed)
        self._pending_forces = None
        self._scheduled_forces.clear()
        self._last_write_saturated = False
        self._external[:] = 0.0
        self._set_forces([0.0] * self.plant.m)
        self._k = 0
        self._seq = 0
        self._first_read = True
        self._plant_ns = 0
        self._t0_ns = time.monotonic_ns()
        self._period_ns_exact = period_s * 1e9

    def _zero_output(self) -> None:
        self._pending_forces = None
        self._scheduled_forces.clear()
        self._set_forces([0.0] * self.plant.m)

    def _read(self) -> Sample:
        if self._clock is CLOCK_SIMULATED:
            if self._first_read:
                self._first_read = False
            else:
                self._step_ns(round((self._k + 1) * self._period_ns_exact))
                self._k += 1
                if self._pending_forces is not None:
                    self._set_forces(self._pending_forces)
                    self._pending_forces = None
            t_ns = round(self._k * self._period_ns_exact)
        else:
            t_ns = time.monotonic_ns() - self._t0_ns
            self._advance_to(t_ns)
        return self._sample(t_ns)

    def _write(self, command: Sequence[float]) -> None:
        m = self._m
        try:
            values = [float(command[j]) for j in range(m)]
        except (TypeError, ValueError, IndexError) as err:
            self._zero_output()
            raise HardwareError(f"sim: write({command!r}) is not {m} numbers; output set to 0") from err
        if not all(map(math.isfinite, values)):
            self._zero_output()
            raise HardwareError(f"sim: write({values!r}) is not finite; output set to 0")
        saturated = False
        if self._volts_input:
            forces = []
            for v in values:
                daq, amp, force, sat = self._signal_chain(v)
                forces.append(force)
                saturated = saturated or sat
            self._applied_daq_v, self._applied_amp_v = daq, amp
        else:
            forces = [self._gain * v for v in values]
        self._last_write_saturated = saturated
        if self._clock is CLOCK_HOST:
            now_ns = time.monotonic_ns() - self._t0_ns
            self._advance_to(now_ns)
            if self._delay_ticks:
                self._scheduled_forces.append((now_ns + round(self._period_ns_exact), forces))
                return
        elif self._delay_ticks:
            self._pending_forces = forces
            return
        self._set_forces(forces)

    def _close(self) -> None:
        self._zero_output()

    # --- the plant ------------------------------------------------------------------------------------
    def _set_forces(self, forces: Sequence[float]) -> None:
        self._forces = list(forces)
        self._applied_force_n = self._forces[0]
        self._refresh_force(self._plant_ns)

    def _refresh_force(self, t_ns: int) -> None:
        f = self._gen.force
        f[:] = self._external
        for j, v in enumerate(self._forces):
            f[j] += v
        for axis, start, end, value in self._disturbances:
            if start <= t_ns < end:
                f[axis] += value

    def _step_ns(self, t_ns: int) -> None:
        """Integrate to ``t_ns``, splitting the interval where a disturbance starts or ends."""
        if not self._disturbances:  # the force is what the last write set: nothing to split or refresh
            if self._plant_ns < t_ns:
                dt_s = (t_ns - self._plant_ns) * 1e-9
                self._gen.advance(self._y, dt_s, max(1, math.ceil(dt_s / self._internal_step_s - 1e-9)))
                self._plant_ns = t_ns
            return
        while self._plant_ns < t_ns:
            stop = t_ns
            for _, start, end, _ in self._disturbances:
                for edge in (start, end):
                    if self._plant_ns < edge < stop:
                        stop = edge
            dt_s = (stop - self._plant_ns) * 1e-9
            self._refresh_force(self._plant_ns)
            n = max(1, math.ceil(dt_s / self._internal_step_s - 1e-9))
            self._gen.advance(self._y, dt_s, n)
            self._plant_ns = stop
        self._refresh_force(self._plant_ns)

    def _advance_to(self, t_ns: int) -> None:
        while self._scheduled_forces and self._scheduled_forces[0][0] <= t_ns:
            due_ns, forces = self._scheduled_forces.popleft()
            self._step_ns(due_ns)
            self._set_forces(forces)
        self._step_ns(t_ns)

    def _sample(self, t_ns: int) -> Sample:
        # on plain floats: numpy's isfinite and a per-sensor loop over arrays cost more than the plant step
        y = self._y.tolist()
        if not all(map(math.isfinite, y)):
            raise HardwareError(f"sim: the simulated plant diverged (state {y})")
        q = y[: 2 * self._n]
        if self._noise_std > 0:
            noise = self._rng.normal(0.0, self._noise_std, len(self._scales)).tolist()
            counts = [
                count(q[axis], grid + e) for (count, axis, grid), e in zip(self._channels, noise, strict=True)
            ]
        else:
            counts = [count(q[axis], grid + 0.0) for count, axis, grid in self._channels]
        bits = 0
        if self._state is STATE_ARMED:
            bits |= _ARMED
        if self._last_write_saturated:
            bits |= _SATURATED
        if self._gen.mode == MODE_STUCK:
            bits |= _STUCK
        seq = self._seq
        self._seq = seq + 1
        sim = self._sim_values(t_ns) if self._reports else None
        if self._exact:
            return Sample(t_ns, seq, tuple(counts), _FLAGS[bits], tuple(q), sim)
        return Sample(t_ns, seq, tuple(counts), _FLAGS[bits], None, sim)

    def _sim_values(self, t_ns: int) -> tuple[float, ...]:
        """The auxiliary states now and the disturbance per scheduled axis from ``t_ns`` on."""
        aux = self._y[2 * self._n :].tolist()
        for i in self._pushed_axes:
            aux.append(sum(v for a, start, end, v in self._disturbances if a == i and start <= t_ns < end))
        return tuple(aux)

    # --- inspection for tests and tools ---------------------------------------------------------------
    @property
    def true_state(self) -> NDArray[np.float64]:
        """The plant's true state (q, q̇), a copy."""
        return self._y[: 2 * self._n].copy()

    @property
    def auxiliary_state(self) -> NDArray[np.float64]:
        """The rig's auxiliary states now (the wheel's contact point), a copy."""
        return self._y[2 * self._n :].copy()

    def set_state(self, state: ArrayLike) -> None:
        arr = np.asarray(state, dtype=float)
        if arr.shape != (2 * self._n,) or not np.all(np.isfinite(arr)):
            raise ConfigError(f"sim: set_state needs {2 * self._n} finite numbers (q, q̇), got {state!r}")
        self._y[: 2 * self._n] = arr
        self._gen.reset_mode(self._y)

    @property
    def stuck(self) -> bool:
        return self._gen.mode == MODE_STUCK

    @property
    def friction_mode(self) -> int:
        return self._gen.mode if self._gen.friction is not None else MODE_FREE

    @property
    def external_force_n(self) -> float:
        return float(self._external[0])

    @external_force_n.setter
    def external_force_n(self, force_n: float) -> None:
        f = float(force_n)
        if not math.isfinite(f):
            raise ConfigError(f"sim: external_force_n {force_n!r} is not a finite force")
        self._external[0] = f
        self._refresh_force(self._plant_ns)

    @property
    def holding_force_n(self) -> float:
        n = self._n
        return self._gen.holding_force(self._y[:n], self._y[n : 2 * n])

    def energy_j(self) -> float:
        n = self._n
        return float(self.plant.energy_j(self._y[:n], self._y[n : 2 * n]))
