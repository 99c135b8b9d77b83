"""A run's tick statistics: lateness and work per tick, the lateness histogram, late runs and the
overrun policy, the tracking error and the maxima the summary reports."""

from __future__ import annotations

import array
import bisect
from collections.abc import Callable, Sequence
from typing import Any

from labd.loop.control import LATENESS_BUCKETS_NS, Ctl
from labd.safety import FaultCode, SafetyMonitor
from logs.ring import TickRing


class TickStats:
    """Counted once per tick after the record is handed off (outside the tick's measured work)."""

    def __init__(
        self,
        n_ticks: int,
        words: Any,
        safety: SafetyMonitor,
        ring: TickRing,
        *,
        record: Sequence[float],
        errors: Sequence[tuple[int, int]],
        n_axes: int,
        n_inputs: int,
        half_period_ns: int,
        max_late: int,
        overrun_fault: bool,
    ) -> None:
        self.lateness = array.array("q", bytes(8 * n_ticks))
        self.work = array.array("q", bytes(8 * n_ticks))
        self.words = words
        self.safety = safety
        self.push_event = ring.push_event
        self.record = record
        self.errors = tuple(errors)  # (position, desired) record indices of the tracked axes
        self.q_slice = slice(0, n_axes)  # controllers.base layout
        self.half_period_ns = half_period_ns
        self.max_late = max_late
        self.overrun_fault = overrun_fault
        self._hist = int(Ctl.HIST)
        self._bucket = bisect.bisect_right
        self._ticks_words = (
            int(Ctl.TICKS),
            int(Ctl.LATE_TICKS),
            int(Ctl.LATENESS_LAST_NS),
            int(Ctl.WORK_LAST_NS),
        )
        self.late_ticks = 0
        self.late_run = 0
        self.last_late = -2
        self.overrun_events = 0
        self.max_abs_q = [0.0] * n_axes
        self.max_abs_cmd = [0.0] * n_inputs
        self.tally = self._tally()

    @property
    def sum_sq_err(self) -> float:
        return self._errors[0]

    @property
    def max_abs_err(self) -> float:
        return self._errors[1]

    @property
    def max_lateness(self) -> int:
        return self._max_lateness[0]

    def _tally(self) -> Callable[[int, int, int, Sequence[float]], None]:
        """``tally(k, lateness, work_ns, applied)``: tick ``k``'s lateness, work, histogram bucket,
        tracking error and maxima. A closure: its state is in cells, not attributes looked up per tick."""
        lateness_arr, work_arr, words, record = self.lateness, self.work, self.words, self.record
        hist, bucket, errors, q_slice = self._hist, self._bucket, self.errors, self.q_slice
        max_q, max_cmd = self.max_abs_q, self.max_abs_cmd
        err = self._errors = [0.0, 0.0]  # sum of squares, max |error|
        max_late = self._max_lateness = [0]

        def tally(k: int, lateness: int, work_ns: int, applied: Sequence[float]) -> None:
            lateness_arr[k] = lateness
            work_arr[k] = work_ns
            if lateness > max_late[0]:
                max_late[0] = lateness
            words[hist + bucket(LATENESS_BUCKETS_NS, lateness)] += 1.0
            for iq, iqd in errors:
                e = record[iq] - record[iqd]
                err[0] += e * e
                if abs(e) > err[1]:
                    err[1] = abs(e)
            for i, v in enumerate(record[q_slice]):
                if v > max_q[i] or -v > max_q[i]:
                    max_q[i] = abs(v)
            for j, v in enumerate(applied):
                if v > max_cmd[j] or -v > max_cmd[j]:
                    max_cmd[j] = abs(v)

        return tally

    def late(self, k: int, lateness: int, t_s: float, code: int) -> int:
        """Tick ``k`` was more than half a period late: count it, and apply the overrun policy when it
        ends ``loop.max_consecutive_late`` late ticks in a row. Returns the tick's fault code."""
        self.late_ticks += 1
        self.late_run = self.late_run + 1 if self.last_late == k - 1 else 1
        self.last_late = k
        if self.late_run == self.max_late:
            if self.overrun_fault:
                return self.safety.latch(
                    FaultCode.OVERRUN,
                    t_s,
                    f"{self.late_run} consecutive late ticks (> {self.half_period_ns / 1000:.0f} µs late)",
                )
            self.overrun_events += 1
            self.push_event(
                "overrun", {"t_s": t_s, "consecutive_late": self.late_run, "lateness_us": lateness / 1000}
            )
        return code

    def progress(self, k: int, lateness: int, work_ns: int) -> None:
        """The owner's view of the run so far (written when the live words are)."""
        words = self.words
        w_ticks, w_late, w_lateness, w_work = self._ticks_words
        words[w_ticks] = k
        words[w_late] = self.late_ticks
        words[w_lateness] = lateness
        words[w_work] = work_ns

    def finish(self, ticks: int) -> None:
        words = self.words
        words[Ctl.TICKS] = ticks
        words[Ctl.LATE_TICKS] = self.late_ticks
        words[Ctl.LATENESS_MAX_NS] = self.max_lateness
