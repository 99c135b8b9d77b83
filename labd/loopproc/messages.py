"""What the owner and the loop process say to each other over their pipe: typed, frozen records.

The fast things (e-stop, stop, the live tick) go through shared words (:class:`labd.loop.LoopControl`);
the pipe carries only the rare ones below. Errors cross as exceptions that survive pickling
(:func:`labd.loopproc.server.portable`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from labd.runs import ResolvedRun

# --- owner → loop process -------------------------------------------------------------------------


@dataclass(frozen=True)
class StartRun:
    """Arm the backend and run ``resolved``, handing ticks to the ring called ``ring_name``."""

    resolved: ResolvedRun
    ring_name: str


@dataclass(frozen=True)
class Reset:
    """Clear latched faults if the rig is disarmed and at rest."""


@dataclass(frozen=True)
class Close:
    """Close the backend (0 V) and exit."""


ToLoop = StartRun | Reset | Close


# --- loop process → owner -------------------------------------------------------------------------


@dataclass(frozen=True)
class Ready:
    """The backend is open, disarmed at 0 V: its name, clock, max_rate_hz, supports_on_blocks, pid."""

    info: dict[str, Any]


@dataclass(frozen=True)
class OpenFailed:
    """The backend would not open; the loop process exits after sending this."""

    error: BaseException


@dataclass(frozen=True)
class Accepted:
    """Run ``run_id`` is armed and ticking; ``info`` is what the loop reported at arming."""

    run_id: str
    info: dict[str, Any]


@dataclass(frozen=True)
class Refused:
    """Run ``run_id`` did not start (nothing moved): why."""

    run_id: str
    error: BaseException


@dataclass(frozen=True)
class Finished:
    """Run ``run_id`` ended at 0 V: its state (a :class:`~labd.runs.RunState` value) and summary."""

    run_id: str
    state: str
    summary: dict[str, Any]
    ticks: int


@dataclass(frozen=True)
class ResetDone:
    """Latched faults may be cleared: the rig is disarmed and at rest."""


@dataclass(frozen=True)
class ResetRefused:
    """The reset was refused (still armed, or the cart is moving): why."""

    error: BaseException


FromLoop = Ready | OpenFailed | Accepted | Refused | Finished | ResetDone | ResetRefused
#: replies the owner waits for (``Finished`` is handled as it arrives)
Reply = Accepted | Refused | ResetDone | ResetRefused
