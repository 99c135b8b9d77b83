"""One pacer per pacing mode, chosen once per run: how the loop waits for a tick and how late it was.

Each pacer has the same members, bound into locals before the first tick (``start()`` is called just
before it):

- ``wait()`` → the wake time (``perf_counter_ns``); host deadlines sleep, then spin; the DAQ's read
  and a simulated clock do not wait here (``wait`` is the clock itself);
- ``lateness(t_wake, t_read, sample_t_ns, t_s)`` → ns late (host: against the deadline, then the next
  deadline is set; DAQ: against the DAQ's own sample grid);
- ``keep_up(t_s)`` → every 64 ticks; only a fast run waits there, for the log writer;
- ``work_from_read`` — a DAQ read is mostly waiting, so its work starts when the read returns.
"""

from __future__ import annotations

import time
from typing import Protocol

from labd.loop.pacing import Pacing
from labd.loop.signals import LoopSignals, _Wake
from logs.ring import TickRing

#: consecutive one-period-spaced late DAQ samples after which the lateness floor follows the DAQ's grid
REANCHOR_SAMPLES = 4

_FAR = 1 << 62


class Pacer(Protocol):
    work_from_read: bool
    gap_ticks: int  # ticks the DAQ's grid moved by (DAQ pacing), for the summary

    def start(self) -> None: ...

    def wait(self) -> int: ...

    def lateness(self, t_wake: int, t_read: int, sample_t_ns: int, t_s: float) -> int: ...

    def keep_up(self, t_s: float) -> None: ...


class HostPacer:
    """Absolute host-clock deadlines: sleep to ``spin_ns`` before the deadline, then spin.

    SIGUSR1 (an e-stop) wakes the sleep at once; a loop behind by more than a period re-anchors its
    deadlines rather than bursting to catch up.
    """

    work_from_read = False
    gap_ticks = 0

    def __init__(self, period_ns: int, spin_ns: int, signals: LoopSignals) -> None:
        self.period_ns = period_ns
        self.spin_ns = spin_ns
        self.signals = signals
        self.deadline = 0

    def start(self) -> None:
        self.deadline = time.perf_counter_ns() + 2 * self.period_ns

    def wait(self) -> int:
        perf = time.perf_counter_ns
        deadline = self.deadline
        now = perf()
        if now < deadline - self.spin_ns:
            signals = self.signals
            try:
                signals.sleeping = True
                time.sleep((deadline - self.spin_ns - now) * 1e-9)
                signals.sleeping = False
            except _Wake:
                return perf()  # e-stop or signal: run this tick now
        while perf() < deadline:
            pass
        return perf()

    def lateness(self, t_wake: int, t_read: int, sample_t_ns: int, t_s: float) -> int:
        period_ns = self.period_ns
        lateness = t_wake - self.deadline
        # behind by more than a period: re-anchor rather than burst
        self.deadline = (t_wake if lateness > period_ns else self.deadline) + period_ns
        return lateness

    def keep_up(self, t_s: float) -> None:
        pass


class DaqPacer:
    """The DAQ's samples pace the run (``backend.read()`` blocks); lateness is the host's offset from the
    sample time above the smallest offset seen (the transport's fixed latency).

    Samples arriving one period apart but all late against that floor mean the DAQ's grid moved (a
    gap): after :data:`REANCHOR_SAMPLES` of them the floor follows, and the gap counts once.
    """

    work_from_read = True
    wait = staticmethod(time.perf_counter_ns)

    def __init__(self, period_ns: int, ring: TickRing) -> None:
        self.period_ns = period_ns
        self.half_period_ns = period_ns // 2
        self.spacing_lo, self.spacing_hi = 0.75 * period_ns, 1.25 * period_ns
        self.push_event = ring.push_event
        self.min_offset = _FAR
        self.shifted = 0
        self.shifted_min = _FAR
        self.prev_read = 0
        self.gap_ticks = 0

    def start(self) -> None:
        pass

    def lateness(self, t_wake: int, t_read: int, sample_t_ns: int, t_s: float) -> int:
        offset = t_read - sample_t_ns
        if offset < self.min_offset:
            self.min_offset = offset
        lateness = offset - self.min_offset
        if lateness > self.half_period_ns and self.spacing_lo <= t_read - self.prev_read <= self.spacing_hi:
            self.shifted += 1
            if offset < self.shifted_min:
                self.shifted_min = offset
            if self.shifted >= REANCHOR_SAMPLES:
                shift = self.shifted_min - self.min_offset
                self.gap_ticks += round(shift / self.period_ns)
                self.push_event("daq_gap", {"t_s": t_s, "shift_us": shift / 1000})
                self.min_offset = self.shifted_min
                lateness = offset - self.min_offset
                self.shifted, self.shifted_min = 0, _FAR
        else:
            self.shifted, self.shifted_min = 0, _FAR
        self.prev_read = t_read
        return lateness

    def keep_up(self, t_s: float) -> None:
        pass


class FastPacer:
    """A simulated clock: no waiting, never late; the loop outruns the log writer, so it lets the
    writer catch up when the ring is nearly full (nothing here is real time)."""

    work_from_read = False
    gap_ticks = 0
    wait = staticmethod(time.perf_counter_ns)

    def __init__(self, ring: TickRing) -> None:
        self.ring = ring
        self.margin = ring.capacity - 128

    def start(self) -> None:
        pass

    def lateness(self, t_wake: int, t_read: int, sample_t_ns: int, t_s: float) -> int:
        return 0

    def keep_up(self, t_s: float) -> None:
        ring = self.ring
        if ring.backlog < self.margin:
            return
        consumed = ring.consumed
        stalled_since = time.monotonic()
        while ring.backlog >= ring.capacity // 2:
            if ring.writer_failed:
                return  # the push that follows raises and the run faults
            if ring.consumed != consumed:
                consumed = ring.consumed
                stalled_since = time.monotonic()
            elif time.monotonic() - stalled_since > 2.0:
                return  # the writer made no progress for 2 s: stalled or dead
            time.sleep(0.002)


def pacer_for(pacing: Pacing, *, period_ns: int, spin_ns: int, signals: LoopSignals, ring: TickRing) -> Pacer:
    """The run's pacer (host deadlines start two periods after :meth:`~HostPacer.start`)."""
    if pacing is Pacing.HOST:
        return HostPacer(period_ns, spin_ns, signals)
    if pacing is Pacing.DAQ:
        return DaqPacer(period_ns, ring)
    return FastPacer(ring)
