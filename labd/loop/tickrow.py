"""The tick record the loop hands to the log: one preallocated row in the run's schema order, refilled
each tick (logs/record.py defines the fields)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from hw.base import Sample
from labd.safety import SafetyMonitor
from logs.record import TickSchema


class TickRow:
    """The row and the indices of its fields, found once per run; :attr:`fill` writes a tick into it.

    The control fields are the pipeline's record as it stands after the law; the command fields are
    what the loop got from the law (NaN included, also on a tick the law was skipped), or from the
    open-loop profile (law and command alike, no feed-forward).
    """

    def __init__(
        self,
        schema: TickSchema,
        layout: Any,
        record: Sequence[float],
        safety: SafetyMonitor,
        *,
        open_loop: bool,
    ) -> None:
        idx = schema.index
        self.row: list[float | int] = [0] * len(schema.fields)
        self.i_t, self.i_status = idx("t_ns"), idx("status")
        cs = schema.control_slice
        self.i_law = tuple(cs.start + i for i in layout.law)
        self.i_ff = tuple(cs.start + i for i in layout.feedforward)
        self.i_cmd = tuple(cs.start + i for i in layout.command)
        a0 = idx(schema.applied[0])
        self.applied = slice(a0, a0 + len(schema.applied))
        self.i_sat, self.i_fault = idx("saturated"), idx("fault")
        self.i_timing = tuple(
            idx(k) for k in ("lateness_ns", "read_ns", "observe_ns", "control_ns", "write_ns")
        )
        self.fill = self._filler(schema, record, safety, open_loop)

    def _filler(
        self, schema: TickSchema, record: Sequence[float], safety: SafetyMonitor, open_loop: bool
    ) -> Callable[..., None]:
        """The per-tick writer: a closure over the row and its indices (a cell load per index rather
        than an attribute load: a microsecond a tick less on the lab PC, measured against a method)."""
        row, idx = self.row, schema.index
        i_t, i_seq, i_status, i_sat, i_fault, i_log = (
            self.i_t,
            idx("seq"),
            self.i_status,
            self.i_sat,
            self.i_fault,
            idx("log_ns"),
        )
        i_late, i_read, i_obs, i_ctrl, i_write = self.i_timing
        c0 = idx(schema.counts[0])
        counts = slice(c0, c0 + len(schema.counts))
        control, applied_slice = schema.control_slice, self.applied
        # the simulator's own fields (auxiliary states, disturbances): only a simulated run has them
        n_sim = len(schema.sim_fields)
        sim = slice(len(schema.names) - n_sim, len(schema.names))
        # (command index, law index, feed-forward index) per input; open loop writes all three
        cmd = tuple(zip(self.i_cmd, self.i_law, self.i_ff, strict=True))

        def fill(
            sample: Sample,
            t_ns: int,
            status: int,
            commands: Sequence[float],
            applied: Sequence[float],
            lateness: int,
            t_wake: int,
            t_read: int,
            t_obs: int,
            t_ctrl: int,
            t_write: int,
            log_ns: int,
        ) -> None:
            row[i_t] = t_ns
            row[i_seq] = sample.seq
            row[counts] = sample.counts
            row[i_status] = status
            row[control] = record
            if n_sim:
                row[sim] = _sim_values(sample.sim, n_sim)
            if open_loop:
                for j, (i_cmd, i_law, i_ff) in enumerate(cmd):
                    row[i_law] = row[i_cmd] = commands[j]
                    row[i_ff] = 0.0
            else:
                for j, (i_cmd, _, _) in enumerate(cmd):
                    row[i_cmd] = commands[j]
            row[applied_slice] = applied
            row[i_sat] = safety.saturated
            row[i_fault] = safety.code  # the tick's: a fault latched this tick ends the run
            row[i_late] = lateness
            row[i_read] = t_read - t_wake
            row[i_obs] = t_obs - t_read
            row[i_ctrl] = t_ctrl - t_obs
            row[i_write] = t_write - t_ctrl
            row[i_log] = log_ns

        return fill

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


def _sim_values(values: tuple[float, ...] | None, n: int) -> tuple[float, ...]:
    """A sample's simulator fields, checked against the run's schema (a backend that reports none or
    the wrong number is a wiring error: the run stops with an internal fault, 0 V)."""
    if values is None or len(values) != n:
        raise RuntimeError(f"the backend reported simulator fields {values!r}, the run's schema has {n}")
    return values
