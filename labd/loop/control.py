"""The loop's shared control block: requests in (e-stop, stop, abort), live words and counters out;
the loop writes the live words through :class:`LiveWriter`."""

from __future__ import annotations

import ctypes
import enum
import math
from collections.abc import Sequence
from multiprocessing.sharedctypes import RawArray
from typing import Any

from labd.runs import RunState
from logs.record import TickSchema

#: lateness histogram bucket upper bounds, ns (Prometheus-style; the last bucket is +Inf)
LATENESS_BUCKETS_NS: tuple[int, ...] = (
    5_000,
    10_000,
    20_000,
    50_000,
    100_000,
    200_000,
    500_000,
    1_000_000,
    2_000_000,
    5_000_000,
    10_000_000,
    20_000_000,
)


class Ctl(enum.IntEnum):
    """Word indices of :class:`LoopControl` (float64 words shared by the loop and its owner)."""

    ATTENTION = 0  # set by the owner whenever it sets a request below: one load per tick
    ESTOP = 1  # e-stop requested (latched until reset)
    STOP = 2  # stop the run: ramp to 0 V over safety.stop_ramp_s
    ABORT = 3  # stop the run now (signal): 0 V on the next tick
    LOG_FAULT = 4  # the owner saw the log writer fail
    ESTOP_REQUEST_NS = 5  # time.monotonic_ns() of the e-stop request
    ESTOP_DONE_NS = 6  # time.monotonic_ns() when 0 V was written after it
    RUN_STATE = 7  # index into RUN_STATES
    ARMED = 8
    FAULT = 9  # latched FaultCode (0 = none)
    RUN_SERIAL = 10  # +1 per run started
    TICKS = 11  # ticks done in the current run
    LIVE_SEQ = 12  # seqlock over T_S and the live words: odd while they are being written
    T_S = 13
    LATE_TICKS = 23
    LATENESS_LAST_NS = 24
    LATENESS_MAX_NS = 25
    WORK_LAST_NS = 26
    HEARTBEAT_NS = 27  # time.monotonic_ns() of the last tick (or idle beat)
    HIST = 32  # LATENESS_BUCKETS_NS + 1 counts from here (current run)


#: the first live word (one per live field of the rig, up to LIVE_CAPACITY)
LIVE_BASE = int(Ctl.HIST) + len(LATENESS_BUCKETS_NS) + 1
LIVE_CAPACITY = 64
_CTL_WORDS = LIVE_BASE + LIVE_CAPACITY
RUN_STATES: tuple[RunState, ...] = tuple(RunState)
_LIVE_SEQ, _T_S = int(Ctl.LIVE_SEQ), int(Ctl.T_S)


def live_fields(schema: TickSchema, layout: Any) -> tuple[str, ...]:
    """The tick fields the live stream carries: each axis's position, desired position and rate
    estimate, then each input's applied command (the cart: x_m, x_d_m, dx_hat_mps, theta_rad …)."""
    names = schema.control_fields
    out: list[str] = []
    for i in range(layout.n):
        out += [names[layout.position[i]], names[layout.desired[i]], names[layout.rate_estimate[i]]]
    out += schema.applied
    return tuple(out[:LIVE_CAPACITY])


class LoopControl:
    """A few shared float64 words between the loop and whoever owns it: requests in, live state out.

    Built on :func:`multiprocessing.sharedctypes.RawArray`, so it can be handed to a spawned process
    as an argument; single aligned 8-byte stores, no locks (the live words use a seqlock).
    """

    def __init__(self, words: Any | None = None, live_fields: tuple[str, ...] = ()) -> None:
        self.words: Any = words if words is not None else RawArray(ctypes.c_double, _CTL_WORDS)
        self.live_fields = tuple(live_fields)[:LIVE_CAPACITY]
        self._live = tuple(
            [("t_s", int(Ctl.T_S))] + [(name, LIVE_BASE + j) for j, name in enumerate(self.live_fields)]
        )

    def __getstate__(self) -> dict[str, Any]:
        return {"words": self.words, "live_fields": self.live_fields}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["words"], state.get("live_fields", ()))  # type: ignore[misc]

    def live_slots(self, schema: TickSchema) -> list[tuple[int, int]]:
        """(live word, tick-record index) for each live field this schema has."""
        names = schema.names
        return [(LIVE_BASE + j, names.index(f)) for j, f in enumerate(self.live_fields) if f in names]

    def __getitem__(self, i: int) -> float:
        return float(self.words[i])

    def __setitem__(self, i: int, v: float) -> None:
        self.words[i] = v

    def request(self, which: Ctl) -> None:
        self.words[which] = 1.0
        self.words[Ctl.ATTENTION] = 1.0

    def live(self) -> dict[str, float]:
        """A consistent copy of the latest tick's live values (seqlock read)."""
        w = self.words
        for _ in range(1000):
            s0 = w[Ctl.LIVE_SEQ]
            if int(s0) % 2:
                continue
            out = {name: float(w[i]) for name, i in self._live}
            if w[Ctl.LIVE_SEQ] == s0:
                return out
        return {name: float(w[i]) for name, i in self._live}

    def run_state(self) -> RunState:
        return RUN_STATES[int(self.words[Ctl.RUN_STATE])]

    def lateness_histogram(self) -> list[tuple[float, int]]:
        """(upper bound in µs, count) per bucket of the current run; the last bound is +inf."""
        bounds = [b / 1000.0 for b in LATENESS_BUCKETS_NS] + [math.inf]
        return [(b, int(self.words[Ctl.HIST + i])) for i, b in enumerate(bounds)]

    def clear_run_words(self) -> None:
        w = self.words
        i: int
        for i in (
            Ctl.STOP,
            Ctl.ABORT,
            Ctl.LOG_FAULT,
            Ctl.TICKS,
            Ctl.LATE_TICKS,
            Ctl.LATENESS_LAST_NS,
            Ctl.LATENESS_MAX_NS,
            Ctl.WORK_LAST_NS,
        ):
            w[i] = 0.0
        for i in range(len(LATENESS_BUCKETS_NS) + 1):
            w[Ctl.HIST + i] = 0.0
        # no live values until this run's first tick (the last run's would read as this one's)
        w[Ctl.LIVE_SEQ] += 1.0
        w[Ctl.T_S] = math.nan
        w[Ctl.LIVE_SEQ] += 1.0
        w[Ctl.ATTENTION] = 1.0 if w[Ctl.ESTOP] else 0.0


class LiveWriter:
    """The loop's side of the live words' seqlock: a tick's time and live fields, odd while written."""

    def __init__(self, control: LoopControl, schema: TickSchema) -> None:
        self.words = control.words
        self.slots = tuple(control.live_slots(schema))  # (live word, tick-record index)

    def publish(self, t_s: float, row: Sequence[float | int]) -> None:
        words = self.words
        words[_LIVE_SEQ] += 1.0
        words[_T_S] = t_s
        for w, i in self.slots:
            words[w] = row[i]
        words[_LIVE_SEQ] += 1.0
