"""The tick record the loop hands to the log: one preallocated row in the run's schema order, refilled
each tick (logs/record.py defines the fields)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from hw.base import Sample
from labd.safety import SafetyMonitor
from logs.record import TickSchema


class TickRow:
    """The row and the indices of its fields, found once per run.

    The control fields are the pipeline's record as it stands after the law; the command fields are
    what the loop got from the law (NaN included, also on a tick the law was skipped), or from the
    open-loop profile (law and command alike, no feed-forward).
    """

    __slots__ = (
        "applied",
        "control",
        "counts",
        "i_cmd",
        "i_ctrl",
        "i_fault",
        "i_ff",
        "i_late",
        "i_law",
        "i_log",
        "i_obs",
        "i_read",
        "i_sat",
        "i_seq",
        "i_status",
        "i_t",
        "i_write",
        "n_sim",
        "open_loop",
        "record",
        "row",
        "safety",
        "sim",
    )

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
        n_inputs = len(schema.applied)
        self.record = record  # the pipeline's, updated in place by each tick's observe and control
        self.safety = safety
        self.row: list[float | int] = [0] * len(schema.fields)
        self.i_t, self.i_seq, self.i_status = idx("t_ns"), idx("seq"), idx("status")
        c0 = idx(schema.counts[0])
        self.counts = slice(c0, c0 + len(schema.counts))
        cs = schema.control_slice
        self.control = cs
        # the simulator's own fields (auxiliary states, disturbances): only a simulated run has them
        self.n_sim = len(schema.sim_fields)
        self.sim = slice(len(schema.names) - self.n_sim, len(schema.names))
        self.i_law = tuple(cs.start + i for i in layout.law)
        self.i_ff = tuple(cs.start + i for i in layout.feedforward)
        self.i_cmd = tuple(cs.start + i for i in layout.command)
        a0 = idx(schema.applied[0])
        self.applied = slice(a0, a0 + n_inputs)
        self.i_sat, self.i_fault = idx("saturated"), idx("fault")
        self.i_late, self.i_read, self.i_obs, self.i_ctrl, self.i_write, self.i_log = (
            idx(k) for k in ("lateness_ns", "read_ns", "observe_ns", "control_ns", "write_ns", "log_ns")
        )
        self.open_loop = open_loop

    def fill(
        self,
        sample: Sample,
        t_ns: int,
        status: int,
        commands: Sequence[float],
        applied: Sequence[float],
        code: int,
        lateness: int,
        times: tuple[int, int, int, int, int],
        log_ns: int,
    ) -> list[float | int]:
        """The tick's row; ``times`` are the wake, read, observe, control and write ends (perf ns)."""
        row = self.row
        row[self.i_t] = t_ns
        row[self.i_seq] = sample.seq
        row[self.counts] = sample.counts
        row[self.i_status] = status
        row[self.control] = self.record
        if self.n_sim:
            row[self.sim] = _sim_values(sample.sim, self.n_sim)
        if self.open_loop:
            for i_law, i_ff, i_cmd, v in zip(self.i_law, self.i_ff, self.i_cmd, commands, strict=False):
                row[i_law] = v
                row[i_ff] = 0.0
                row[i_cmd] = v
        else:
            for i_cmd, v in zip(self.i_cmd, commands, strict=False):
                row[i_cmd] = v
        row[self.applied] = applied
        row[self.i_sat] = self.safety.saturated
        row[self.i_fault] = code
        row[self.i_late] = lateness
        t_wake, t_read, t_obs, t_ctrl, t_write = times
        row[self.i_read] = t_read - t_wake
        row[self.i_obs] = t_obs - t_read
        row[self.i_ctrl] = t_ctrl - t_obs
        row[self.i_write] = t_write - t_ctrl
        row[self.i_log] = log_ns
        return row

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
        row[self.i_late] = row[self.i_read] = row[self.i_obs] = row[self.i_ctrl] = row[self.i_write] = 0
        return row


def _sim_values(values: tuple[float, ...] | None, n: int) -> tuple[float, ...]:
    """A sample's simulator fields, checked against the run's schema (a backend that reports none or
    the wrong number is a wiring error: the run stops with an internal fault, 0 V)."""
    if values is None or len(values) != n:
        raise RuntimeError(f"the backend reported simulator fields {values!r}, the run's schema has {n}")
    return values
