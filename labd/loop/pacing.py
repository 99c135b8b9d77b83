"""How the loop waits for its ticks (host deadlines, the DAQ's samples, a simulated clock) and how its
process is tuned for it (timer slack, CPU pinning, SCHED_FIFO where permitted)."""

from __future__ import annotations

import ctypes
import enum
import os
import sys
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hw.base import Clock
from labd.core.errors import ConfigError


class Pacing(enum.Enum):
    HOST = "host"  # absolute host-clock deadlines: sleep, then spin
    DAQ = "daq"  # backend.read() blocks until the DAQ's next sample
    SIMULATED = "simulated"  # no waiting: as fast as the CPU allows


def choose_pacing(pacing: str, clock: Clock, realtime: bool | None, backend_name: str) -> Pacing:
    """The pacing for a run, from the config's ``loop.pacing``, the backend clock and --realtime/--fast."""
    if pacing == "auto":
        if clock is Clock.DAQ:
            chosen = Pacing.DAQ
        elif clock is Clock.HOST:
            chosen = Pacing.HOST
        else:
            chosen = Pacing.HOST if realtime else Pacing.SIMULATED
    else:
        chosen = Pacing(pacing)
    if chosen is Pacing.SIMULATED and clock is not Clock.SIMULATED:
        raise ConfigError(
            f"backend {backend_name!r} runs on the {clock.value} clock: it cannot run fast "
            "(loop.pacing 'simulated' / --fast need a simulated clock, e.g. sim.clock = 'simulated')"
        )
    if chosen is Pacing.DAQ and clock is not Clock.DAQ:
        raise ConfigError(f"loop.pacing 'daq': backend {backend_name!r} has no DAQ clock ({clock.value})")
    if realtime is False and chosen is not Pacing.SIMULATED:
        raise ConfigError(
            f"--fast: backend {backend_name!r} runs in real time ({clock.value} clock); fast runs need a "
            "simulated clock"
        )
    return chosen


@dataclass
class ProcessTuning:
    """What :func:`tune_process` managed to do (reported in the run's start event)."""

    timer_slack_ns: int | None = None
    cpu: int | None = None
    sched_fifo: bool = False
    notes: list[str] = field(default_factory=list)
    saved_cpus: set[int] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "timer_slack_ns": self.timer_slack_ns,
            "cpu": self.cpu,
            "sched_fifo": self.sched_fifo,
            "notes": list(self.notes),
        }


_PR_SET_TIMERSLACK = 29


def loop_cpu(setting: int | str, pacing: Pacing) -> int | None:
    """The CPU a run's loop pins itself to: a number always; ``"auto"`` the last CPU this process may
    use, when it may use two or more and a clock paces the run (a fast run is not pinned); else none."""
    if isinstance(setting, int):
        return setting
    if setting != "auto" or pacing is Pacing.SIMULATED:
        return None
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (OSError, AttributeError):  # no affinity API (not Linux)
        return None
    return cpus[-1] if len(cpus) >= 2 else None


def loop_sched_fifo(setting: bool | str, cpu: int | None, pacing: Pacing) -> bool:
    """Whether a run's loop asks for SCHED_FIFO: never in a fast run; ``"auto"`` when it is pinned
    (a real-time loop spinning on a CPU it shares would starve what else runs there)."""
    if pacing is Pacing.SIMULATED:
        return False
    return cpu is not None if setting == "auto" else bool(setting)


def tune_process(
    *, timer_slack_ns: int, cpu: int | None, sched_fifo: bool, priority: int, spins_whole_period: bool = False
) -> ProcessTuning:
    """Minimise timer slack, pin to a CPU, ask for SCHED_FIFO — each only where the OS permits; a note
    when the kernel's real-time throttling will pause a loop that spins its whole period."""
    tuning = ProcessTuning()
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns), 0, 0, 0) == 0:
                tuning.timer_slack_ns = timer_slack_ns
            else:
                tuning.notes.append(f"timer slack: errno {ctypes.get_errno()}")
        except (OSError, AttributeError) as err:
            tuning.notes.append(f"timer slack: {err}")
    if cpu is not None:
        try:
            tuning.saved_cpus = set(os.sched_getaffinity(0))
            os.sched_setaffinity(0, {cpu})
            tuning.cpu = cpu
        except (OSError, AttributeError, ValueError) as err:
            tuning.notes.append(f"cpu {cpu}: {err}")
    if sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            tuning.sched_fifo = True
        except (OSError, AttributeError) as err:
            tuning.notes.append(f"SCHED_FIFO not permitted: {err}")
        else:
            if spins_whole_period:
                tuning.notes.extend(rt_throttling_notes())
    return tuning


_RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")
_RT_PERIOD = Path("/proc/sys/kernel/sched_rt_period_us")


def rt_throttling_notes() -> list[str]:
    """The kernel's real-time throttling, when it is on: a SCHED_FIFO loop that spins its whole period
    (``loop.spin_us`` at or above the period, as at 1 kHz and 5 kHz by default) may be paused for the
    rest of a ``sched_rt_period_us`` once it has run ``sched_rt_runtime_us`` of it (up to 50 ms each
    second by default), a stall no deadline survives. docs/loop.md says how a lab PC turns it off."""
    try:
        runtime = int(_RT_RUNTIME.read_text())
        period = int(_RT_PERIOD.read_text())
    except (OSError, ValueError):  # not Linux, or no such knob
        return []
    if runtime < 0 or runtime >= period:
        return []
    pause_ms = (period - runtime) / 1000
    return [
        f"the loop spins its whole period at SCHED_FIFO, so the kernel may pause it up to {pause_ms:g} ms "
        f"in every {period / 1e6:g} s (kernel.sched_rt_runtime_us = {runtime} of {period}); a lab PC sets "
        "it to -1 (docs/loop.md)"
    ]


def tune_daq_emulator(*, timer_slack_ns: int, sched_fifo: bool | str, loop_priority: int) -> ProcessTuning:
    """The DAQ emulator stands in for a board whose firmware has a processor to itself: SCHED_FIFO one
    step below the loop (``loop.sched_fifo`` not false), where permitted, and not pinned.

    With the loop pinned to one CPU of a 2-core PC, the log writer keeps to the other, and so, mostly,
    does the emulator: at ordinary priority a writer compressing a chunk (several ms of CPU) held its
    samples back past the host's receive timeout. At real-time priority the writer waits instead, and a
    CPU the loop happens to take is left for the other at once (the kernel pushes a waiting real-time
    task to a CPU that runs only ordinary ones).
    """
    return tune_process(
        timer_slack_ns=timer_slack_ns,
        cpu=None,
        sched_fifo=sched_fifo is not False,
        priority=max(1, loop_priority - 1),
    )


def untune_process(tuning: ProcessTuning | None = None) -> None:
    """Back to SCHED_OTHER and the CPUs it had (an idle rig process must not hold a real-time core)."""
    if tuning is not None and tuning.saved_cpus is not None:
        with suppress(OSError, AttributeError):
            os.sched_setaffinity(0, tuning.saved_cpus)
    with suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
