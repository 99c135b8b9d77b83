"""The tick record the loop hands to the log: one preallocated row in the run's schema order, refilled
each tick (logs/record.py defines the fields)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from labd.core.errors import LogError
from labd.safety import SafetyMonitor
from logs.record import TIMING_FIELDS, TickSchema

#: ``record(k, t_s, t_ns, sample, status, cmd, applied, code, lateness, t_wake, t_read, t_obs, t_ctrl,
#: t_write) -> code``: the loop's record step (:meth:`TickRow.record_step`)
RecordStep = Callable[..., int]


class TickRow:
    """The row and where each of its fields sits, found once per run; the loop writes the fields.

    In the schema's order (:attr:`parts`): the sample (``t_ns``, ``seq``, the counts, ``status``), the
    pipeline's control record as it stands after the law (an open-loop run's profile in its law
    fields, no feed-forward), the simulator's fields (``n_sim`` of them); the command fields — what
    the loop got from the law (NaN included, also on a tick the law was skipped) or the profile — and
    the applied commands; the tail: ``saturated``, ``fault`` and the tick's times
    (logs.record.TIMING_FIELDS).
    """

    def __init__(self, schema: TickSchema, layout: Any, *, open_loop: bool) -> None:
        idx = schema.index
        self.row: list[float | int] = [0] * len(schema.fields)
        self.i_t, self.i_status = idx("t_ns"), idx("status")
        cs = schema.control_slice
        self.i_cmd = tuple(cs.start + i for i in layout.command)
        a0 = idx(schema.applied[0])
        self.applied = slice(a0, a0 + len(schema.applied))
        self.i_sat, self.i_fault = idx("saturated"), idx("fault")
        self.tail = tuple(idx(name) for name, _ in TIMING_FIELDS)  # saturated, fault, lateness … log_ns
        self.i_timing = self.tail[2:-1]  # lateness … write_ns
        n_sim = len(schema.sim_fields)
        c0 = idx(schema.counts[0])
        # the loop writes each part in one slice: they must be runs of adjacent fields
        head = _run_of(schema, [self.i_t, idx("seq"), *range(c0, c0 + len(schema.counts)), self.i_status])
        commands = _run_of(schema, list(self.i_cmd))
        tail = _run_of(schema, list(self.tail))
        #: (sample head, control block, n_sim, the simulator's fields, commands, applied, safety and timing)
        sim = slice(len(schema.names) - n_sim, len(schema.names))
        self.parts = (head, cs, n_sim, sim, commands, self.applied, tail)
        self.open_loop = open_loop

    def record_step(
        self,
        *,
        safety: SafetyMonitor,
        control_record: Sequence[float],
        push: Callable[[list[float | int]], None],
        keep_up: Callable[[float], None],
        hand_off_failed: Callable[[LogError, float, list[float]], tuple[int, list[float]]],
        track: Callable[[list[float | int]], None] | None,
        tally: Callable[[int, int, int, Sequence[float]], None],
        publish: Callable[[float, list[float | int]], None],
        progress: Callable[[int, int, int], None],
        live_mask: int,
        work_from_read: bool,
    ) -> RecordStep:
        """The tick's record step, bound once: fill the row part by part (one slice each: the
        pipeline's ``control_record`` as the law left it), the rig's run figures (``track``), the log's
        ring (a fast run lets its writer keep up every 64 ticks); then, outside the tick's measured
        work, its statistics and, every ``live_mask + 1`` ticks, the live words. Returns the tick's
        fault code (a refused hand-off latches a log fault, 0 V).

        ``log_ns``, the hand-off's time, is the next row's: a cell of the closure."""
        row = self.row
        head, control, n_sim, sim_at, cmd_at, applied_at, tail = self.parts
        perf = time.perf_counter_ns
        log_ns = 0

        def record(
            k: int,
            t_s: float,
            t_ns: int,
            sample: Any,
            status: int,
            cmd: list[float],
            applied: list[float],
            code: int,
            lateness: int,
            t_wake: int,
            t_read: int,
            t_obs: int,
            t_ctrl: int,
            t_write: int,
        ) -> int:
            nonlocal log_ns
            row[head] = (t_ns, sample.seq, *sample.counts, status)
            row[control] = control_record
            if n_sim:
                row[sim_at] = _sim_values(sample.sim, n_sim)
            row[cmd_at], row[applied_at] = cmd, applied
            row[tail] = (safety.saturated, code, lateness, t_read - t_wake, t_obs - t_read, t_ctrl - t_obs,
                         t_write - t_ctrl, log_ns)  # fmt: skip
            if track is not None:
                track(row)
            if not k & 63:
                keep_up(t_s)
            try:
                push(row)
            except LogError as err:
                code, applied = hand_off_failed(err, t_s, applied)
            t_end = perf()
            log_ns = t_end - t_write
            work_ns = t_end - (t_read if work_from_read else t_wake)
            tally(k, lateness, work_ns, applied)
            if not (k + 1) & live_mask:
                publish(t_s, row)
                progress(k + 1, lateness, work_ns)
            return code

        return record

    def read_failed(self, t_ns: int | None, code: int) -> list[float | int]:
        """A tick of its own for a failed read: 0 on every input and the fault; the rest as the last
        tick left it (``t_ns`` None: no sample was read yet)."""
        row = self.row
        if t_ns is not None:
            row[self.i_t] = t_ns
        row[self.i_status] = 0
        for i_cmd in self.i_cmd:
            row[i_cmd] = 0.0
        a = self.applied
        row[a] = [0.0] * (a.stop - a.start)
        row[self.i_sat] = 0
        row[self.i_fault] = code
        for i in self.i_timing:
            row[i] = 0
        return row


def _run_of(schema: TickSchema, indices: list[int]) -> slice:
    """The slice of adjacent fields ``indices`` (ValueError, one line, when they are not adjacent)."""
    if indices != list(range(indices[0], indices[0] + len(indices))):
        names = [schema.names[i] for i in indices]
        raise ValueError(f"tick schema {schema.rig!r}: fields {names} are not adjacent")
    return slice(indices[0], indices[0] + len(indices))


def _sim_values(values: tuple[float, ...] | None, n: int) -> tuple[float, ...]:
    """A sample's simulator fields, checked against the run's schema (a backend that reports none or
    the wrong number is a wiring error: the run stops with an internal fault, 0 V)."""
    if values is None or len(values) != n:
        raise RuntimeError(f"the backend reported simulator fields {values!r}, the run's schema has {n}")
    return values
