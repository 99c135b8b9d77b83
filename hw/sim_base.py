"""What every simulated rig shares (``sim``): the true plant, the clocks, the DAQ and amplifier chain of a
volts input, the lifecycle. :func:`hw.sim.open_sim` picks the simulator for a rig: the carts' numba kernel
(:class:`hw.sim.CartSimBackend`) or the generic rigid-body one (:class:`hw.sim_rig.RigSimBackend`)."""

from __future__ import annotations

import importlib
import math
import time
from abc import abstractmethod
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hw.base import Backend, BackendSetup, Clock, StatusFlags
from hw.sim_config import SimConfig
from rigs.config import RigConfig
from rigs.registry import rig_class

# StatusFlags(int) goes through enum machinery (~1 µs); a sample picks its flags from this table.
_FLAGS: tuple[StatusFlags, ...] = tuple(StatusFlags(i) for i in range(256))


_ARMED = int(StatusFlags.ARMED)


_SATURATED = int(StatusFlags.SATURATED)


_ON_BLOCKS = int(StatusFlags.ON_BLOCKS)


_STUCK = int(StatusFlags.STUCK)


#: the longest tick a single read() may integrate (a longer one is surely a unit mistake)
MAX_PERIOD_S = 10.0


#: RK4 steps one tick may take (the default 25 µs step gives 100 a tick at 400 Hz, 400 000 at 0.1 Hz)
MAX_STEPS_PER_TICK = 1_000_000


def _true_plant(rig: RigConfig, sim: SimConfig, plant: Any | None) -> Any:
    """The simulated rig: the given model, else the configured rig with ``sim.plant``'s numbers."""
    if plant is not None:
        return plant
    return rig_class(rig.model)(sim.plant)


class SimBackend(Backend):
    """The simulated rig behind the :class:`hw.base.Backend` interface (registered as ``"sim"``)."""

    name: ClassVar[str] = "sim"
    hardware: ClassVar[bool] = False
    supports_on_blocks: ClassVar[bool] = True

    def __init__(self, rig: RigConfig, sim: SimConfig, plant: Any | None = None, *, period_s: float) -> None:
        """What every simulated rig shares: the true plant (``plant``, a rig model instance, else the
        configured rig with ``sim.plant``'s numbers), its clock, and the DAQ and amplifier chain of a
        volts input."""
        super().__init__(period_s=period_s)
        self._set_plant(rig, sim, plant)
        self._daq_lsb_v = 2.0 * sim.daq.range_v / 2**sim.daq.dac_bits
        self._daq_code_max = 2 ** (sim.daq.dac_bits - 1) - 1
        self._daq_code_min = -(2 ** (sim.daq.dac_bits - 1))
        self._amp_gain = sim.amplifier.gain
        self._amp_max_v = sim.amplifier.max_output_v
        self._a4_n_per_v = 1.0  # N per DAQ volt: the subclass sets its plant's
        # the output chain now, and the clock (each subclass's _configure starts them again at t = 0)
        self._applied_daq_v = self._applied_amp_v = self._applied_force_n = 0.0
        self._last_write_saturated = False
        self._k = 0
        self._seq = 0
        self._first_read = True
        self._t0_ns = 0
        self._plant_ns = 0
        self._n_sub = 1

    @classmethod
    def from_setup(cls, setup: BackendSetup) -> Self:
        """``sim`` from the registry: the simulator for the configured rig (:func:`open_sim`); a subclass
        builds itself."""
        if cls is SimBackend:
            return open_sim(setup.rig, setup.sim, period_s=setup.period_s)  # type: ignore[return-value]
        return cls(setup.rig, setup.sim, period_s=setup.period_s)

    @abstractmethod
    def _zero_output(self) -> None:
        """0 V (no force) at once, transport delay or not: a delayed command must not arrive after this."""

    # --- what every simulator reports besides the Backend interface (tests, studies, the demo) -------
    model: Any  # the true plant's model (2.1)

    @property
    @abstractmethod
    def true_state(self) -> NDArray[np.float64]:
        """The plant's exact state (q, q̇), axis units."""

    @abstractmethod
    def set_state(self, state: ArrayLike) -> None:
        """Put the plant in state (q, q̇) (tests and studies)."""

    @property
    @abstractmethod
    def stuck(self) -> bool:
        """Whether static friction holds the actuated axis now."""

    @property
    @abstractmethod
    def friction_mode(self) -> int:
        """The friction model's mode (hw._plant / hw.rigid_plant MODE_*)."""

    @property
    @abstractmethod
    def external_force_n(self) -> float:
        """A constant push on the actuated axis, N (or N·m)."""

    @external_force_n.setter
    @abstractmethod
    def external_force_n(self, force_n: float) -> None: ...

    @property
    @abstractmethod
    def holding_force_n(self) -> float:
        """The force static friction holds against now."""

    @abstractmethod
    def energy_j(self) -> float:
        """The plant's mechanical energy now, J."""

    def _set_plant(self, rig: RigConfig, sim: SimConfig, plant: Any | None) -> Any:
        """The parts every simulated rig shares: the true plant, its clock, step, delay, state mode."""
        self.rig = rig
        self.sim = sim
        plant = _true_plant(rig, sim, plant)
        self.plant = plant
        self.n_inputs = plant.m
        self._n = plant.n
        self._clock = Clock.HOST if sim.clock == "host" else Clock.SIMULATED
        self._internal_step_s = sim.internal_step_s
        self._delay_ticks = sim.transport_delay_ticks
        self._exact = sim.exact_states
        return plant

    # --- Backend interface -------------------------------------------------------------------------
    @property
    def clock(self) -> Clock:
        return self._clock

    def configure(self, *, period_s: float, on_blocks: bool = False) -> None:
        """Set the tick period and on-blocks mode and reset the plant to ``sim.initial`` at t = 0.

        ``sim.on_blocks = true`` in the config selects on-blocks mode as well.
        """
        super().configure(period_s=period_s, on_blocks=on_blocks or self.sim.on_blocks)

    def check_configure(self, *, period_s: float, on_blocks: bool = False) -> None:
        super().check_configure(period_s=period_s, on_blocks=on_blocks or self.sim.on_blocks)

    def _arm(self) -> None:
        """On the host clock, a plant not yet advanced starts from ``sim.initial`` now: the time the loop
        took to arm (an isolated plugin's process starting, a loaded machine) is not spent at 0 V (on
        the ball and beam the ball's weight would tip the beam onto its stop meanwhile)."""
        if self._clock is Clock.HOST and self._plant_ns == 0:
            self._t0_ns = time.monotonic_ns()

    def _disarm(self) -> None:
        self._zero_output()

    # --- the signal chain ---------------------------------------------------------------------------
    def _signal_chain(self, volts: float) -> tuple[float, float, float, bool]:
        """(DAQ volts, amplifier volts, motor force N, saturated) for a commanded DAQ voltage."""
        code_f = volts / self._daq_lsb_v + 0.5  # nearest DAC code (bipolar, two's complement)
        saturated = False
        if code_f >= self._daq_code_max + 1:
            code = self._daq_code_max
            saturated = True
        elif code_f < self._daq_code_min:
            code = self._daq_code_min
            saturated = True
        else:
            code = math.floor(code_f)
        daq = code * self._daq_lsb_v
        amp = self._amp_gain * daq
        if amp > self._amp_max_v:
            amp = self._amp_max_v
            saturated = True
        elif amp < -self._amp_max_v:
            amp = -self._amp_max_v
            saturated = True
        # A4 is per DAQ volt (it folds in the gain), so the force per amplifier volt is A4/gain (5.31)
        return daq, amp, (self._a4_n_per_v / self._amp_gain) * amp, saturated

    @property
    def time_s(self) -> float:
        """Simulated time since configure, s."""
        if self._clock is Clock.SIMULATED:
            return self._k * self.period_s
        return self._plant_ns * 1e-9

    @property
    def applied_volts(self) -> float:
        """The DAQ output now driving the amplifier (after clamp, quantisation and transport delay)."""
        return self._applied_daq_v

    @property
    def amplifier_output_v(self) -> float:
        """The amplifier's output voltage now (gain × DAQ volts, clipped at ±max_output_v)."""
        return self._applied_amp_v

    @property
    def motor_force_n(self) -> float:
        """The motor's force on the cart row now, N."""
        return self._applied_force_n

    @property
    def saturated(self) -> bool:
        """Whether the last write was clipped by the DAQ range or the amplifier supply."""
        return self._last_write_saturated

    @property
    def internal_steps_per_tick(self) -> int:
        """Internal integration steps per loop period (simulated clock)."""
        return self._n_sub


#: the simulators by the rig's ``sim_kernel`` ("module:Class", imported when first asked for): the carts'
#: numba kernel, and the generic rigid-body plant on the rig's (2.1) for every other rig
SIMULATORS: dict[str, str] = {"cart": "hw.sim:CartSimBackend", "": "hw.sim_rig:RigSimBackend"}


def open_sim(rig: RigConfig, sim: SimConfig, plant: Any | None = None, *, period_s: float) -> SimBackend:
    """The simulator of rig ``rig`` with its ``[sim]`` section (:data:`SIMULATORS`); ``plant`` replaces
    the true plant built from ``sim.plant`` (a rig model instance)."""
    true_plant = _true_plant(rig, sim, plant)
    module_name, _, attr = SIMULATORS[getattr(true_plant, "sim_kernel", "")].partition(":")
    cls: type[SimBackend] = getattr(importlib.import_module(module_name), attr)
    return cls(rig, sim, true_plant, period_s=period_s)
