"""The one backend interface every rig implements (the simulator, the CAN/serial DAQ, third parties).

Lifecycle: ``configured → armed → disarmed → (armed …) → closed``. The public methods do the shared
work — lifecycle checks, the 0 V rule, idempotent close — and call one protected hook each
(``_configure``, ``_arm``, ``_disarm``, ``_read``, ``_write``, ``_close``) that a backend implements.
Output is 0 V unless armed; ``disarm`` and ``close`` write 0 V first; a backend used as a context
manager leaves 0 V behind on every exit path.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, ClassVar, Self

from hw.can.config import CanConfig
from hw.sim_config import SimConfig
from labd.core.errors import ConfigError, LifecycleError
from rigs.config import RigConfig


class Lifecycle(enum.Enum):
    CONFIGURED = "configured"
    ARMED = "armed"
    DISARMED = "disarmed"
    CLOSED = "closed"


class Clock(enum.Enum):
    """What paces a backend's samples, and so how the loop must wait for the next tick."""

    SIMULATED = "simulated"  # each read() advances the rig by one period; the loop never sleeps
    HOST = "host"  # the rig runs in real time; the loop waits for absolute host deadlines
    DAQ = "daq"  # read() blocks until the DAQ's next sample arrives (hardware-timed)


# the members the tick compares against, as module globals: a member looked up on its Enum class costs
# about ten times a global's lookup (0.1–0.5 µs on Python 3.11), and every read and write does several
STATE_ARMED, STATE_CLOSED = Lifecycle.ARMED, Lifecycle.CLOSED
CLOCK_HOST, CLOCK_SIMULATED = Clock.HOST, Clock.SIMULATED


class StatusFlags(enum.IntFlag):
    """Status bits carried by every sample (the DAQ's status byte on a real rig)."""

    OK = 0
    ARMED = 1 << 0
    FAULT = 1 << 1  # the backend (or DAQ firmware) has latched a fault
    WATCHDOG = 1 << 2  # output zeroed because commands stopped arriving
    SATURATED = 1 << 3  # the last command was clipped (DAQ range or amplifier supply)
    ON_BLOCKS = 1 << 4  # pendulum locked, cart lifted
    STUCK = 1 << 5  # simulator only: the cart is held by static friction
    STALE = 1 << 6  # this sample repeats an old one (no new data)
    BAD_FRAME = 1 << 7  # a malformed frame was seen since the last sample


@dataclass(frozen=True, slots=True)
class Sample:
    """One acquisition: a raw integer count per sensor of the rig, timestamped on the backend's clock."""

    t_ns: int  # acquisition time, ns on the backend's clock (simulated time for the sim clock)
    seq: int  # sequence number, +1 per sample
    counts: tuple[int, ...]  # raw counts in the rig's sensor order (encoders, ADC codes)
    status: StatusFlags
    #: the plant's exact state (q, q̇) — only a simulator in exact-state mode (studies of the law alone)
    state: tuple[float, ...] | None = None
    #: what only a simulator knows, in the run's ``sim`` fields' order (``rigs.schema.sim_fields``): the
    #: rig's auxiliary states, then the disturbance on each scheduled axis; None from a real rig
    sim: tuple[float, ...] | None = None


@dataclass(frozen=True, slots=True)
class BackendSetup:
    """What a backend may see of the configuration — never the whole of it (docs/architecture.md).

    The application builds it (``labd.assembly.backend_setup``); :func:`hw.registry.open_backend` hands
    it to the backend class's :meth:`Backend.from_setup`, which takes the parts that backend needs.
    """

    rig: RigConfig  # which rig model, and its plant, sensors and limits blocks (sizes, scales)
    period_s: float  # the loop's tick period until configure() sets another, s
    max_volts: float  # the safety clamp on every command (safety.max_volts; newtons on a force input)
    sim: SimConfig  # the simulator's own section ([sim])
    can: CanConfig  # the CAN/serial DAQ link's own section ([can])


class Backend(ABC):
    """A rig behind a small, explicit lifecycle. Subclasses implement the ``_hooks``."""

    name: ClassVar[str]
    supports_on_blocks: ClassVar[bool] = False
    #: building it opens a bus, a port or a device (`labd config check` builds only those that do not)
    hardware: ClassVar[bool] = True

    def __init__(self, *, period_s: float) -> None:
        self._state = Lifecycle.CONFIGURED
        self.period_s = period_s
        self.on_blocks = False
        self.n_inputs = 1  # backends for rigs with more inputs set this

    @classmethod
    def from_setup(cls, setup: BackendSetup) -> Self:
        """This backend made from what it may see of the config (what :func:`open_backend` calls).

        The default passes the tick period only; a backend that needs its rig or its own section
        overrides this and hands its constructor just those.
        """
        return cls(period_s=setup.period_s)

    # --- what the loop and the daemon call -------------------------------------------------------
    @property
    def state(self) -> Lifecycle:
        return self._state

    @property
    def armed(self) -> bool:
        return self._state is Lifecycle.ARMED

    @property
    @abstractmethod
    def clock(self) -> Clock:
        """Which clock paces this backend's samples."""

    @property
    def max_rate_hz(self) -> float:
        """The highest tick rate this backend can pace (the transport's limit)."""
        return 20000.0

    def configure(self, *, period_s: float, on_blocks: bool = False) -> None:
        """Set the tick period and on-blocks mode; allowed only while not armed."""
        if self._state in (Lifecycle.ARMED, Lifecycle.CLOSED):
            raise LifecycleError(f"{self.name}: cannot configure while {self._state.value}")
        self.check_configure(period_s=period_s, on_blocks=on_blocks)
        self._configure(period_s, on_blocks)
        self.period_s = period_s
        self.on_blocks = on_blocks
        self._state = Lifecycle.CONFIGURED

    def check_configure(self, *, period_s: float, on_blocks: bool = False) -> None:
        """Raise ConfigError if :meth:`configure` would refuse these values; changes nothing.

        A DAQ's firmware asks this of its plant before it accepts a configuration frame.
        """
        if not period_s > 0:
            raise ConfigError(f"{self.name}: period_s {period_s!r} is not > 0 (seconds)")
        if 1.0 / period_s > self.max_rate_hz * (1 + 1e-9):
            raise ConfigError(
                f"{self.name}: rate {1.0 / period_s:.6g} Hz is above what this backend can pace "
                f"({self.max_rate_hz:.6g} Hz)"
            )
        if on_blocks and not self.supports_on_blocks:
            raise ConfigError(f"{self.name}: this backend cannot do on-blocks runs")
        self._check_configure(period_s, on_blocks)

    def arm(self) -> None:
        """Allow commands. The output stays at 0 V until the first write."""
        if self._state is Lifecycle.CLOSED:
            raise LifecycleError(f"{self.name}: cannot arm a closed backend")
        if self._state is Lifecycle.ARMED:
            return
        self._arm()
        self._state = Lifecycle.ARMED

    def disarm(self) -> None:
        """Write 0 V and refuse further commands until armed again."""
        if self._state is not Lifecycle.ARMED:
            return
        try:
            self._write(self.zero_command)
        finally:
            self._disarm()
            self._state = Lifecycle.DISARMED

    def read(self) -> Sample:
        """The next sample (what "next" means depends on :attr:`clock`)."""
        if self._state is STATE_CLOSED:
            raise LifecycleError(f"{self.name}: cannot read from a closed backend")
        return self._read()

    @property
    def zero_command(self) -> tuple[float, ...]:
        """The safe command: 0 on every input."""
        return (0.0,) * self.n_inputs

    def write(self, command: Sequence[float] | float) -> None:
        """Command every input, in the rig's input order and units (DAQ volts, newtons, N·m); a rig
        with one input may be given a plain number. Refused unless armed.
        """
        if self._state is not STATE_ARMED:
            raise LifecycleError(f"{self.name}: write refused: backend is {self._state.value}, not armed")
        self._write(command if isinstance(command, (list, tuple)) else (command,))

    def pop_events(self) -> list[tuple[str, dict[str, Any]]]:
        """Events seen since the last call (bad frames, DAQ status changes) for the run's ``/events``.

        The loop drains them about ten times a second and at the end of a run. Default: none.
        """
        return []

    def close(self) -> None:
        """Leave 0 V behind and release the rig. Safe to call any number of times."""
        if self._state is Lifecycle.CLOSED:
            return
        try:
            self.disarm()
        finally:
            self._state = Lifecycle.CLOSED
            self._close()

    def __enter__(self) -> Backend:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # --- what a backend implements ---------------------------------------------------------------
    def _check_configure(self, period_s: float, on_blocks: bool) -> None:  # noqa: B027 - optional hook
        """Raise ConfigError for a period / on-blocks mode this backend cannot do (optional)."""

    def _configure(self, period_s: float, on_blocks: bool) -> None:  # noqa: B027 - optional hook
        """Apply a new period / on-blocks mode (optional)."""

    def _arm(self) -> None:  # noqa: B027 - optional hook
        """Enable the output stage (optional)."""

    def _disarm(self) -> None:  # noqa: B027 - optional hook
        """Disable the output stage after 0 V was written (optional)."""

    @abstractmethod
    def _read(self) -> Sample: ...

    @abstractmethod
    def _write(self, command: Sequence[float]) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...
