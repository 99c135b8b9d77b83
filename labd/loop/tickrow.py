"""The tick record the loop hands to the log: one preallocated row in the run's schema order, refilled
each tick (logs/record.py defines the fields)."""

from __future__ import annotations

from typing import Any

from logs.record import TIMING_FIELDS, TickSchema


class TickRow:
    """The row and where each of its fields sits, found once per run; the loop writes the fields.

    In the schema's order: the sample (``t_ns``, ``seq``, the counts, ``status``), the pipeline's
    control record as it stands after the law, the simulator's fields (``n_sim`` of them); the command
    fields — what the loop got from the law (NaN included, also on a tick the law was skipped), or from
    the open-loop profile (then law and command alike, no feed-forward) — and the applied commands; the
    tail: ``saturated``, ``fault`` and the tick's times (logs.record.TIMING_FIELDS).
    """

    def __init__(self, schema: TickSchema, layout: Any, *, open_loop: bool) -> None:
        idx = schema.index
        self.row: list[float | int] = [0] * len(schema.fields)
        self.i_t, self.i_status = idx("t_ns"), idx("status")
        cs = schema.control_slice
        self.i_cmd = tuple(cs.start + i for i in layout.command)
        i_law = tuple(cs.start + i for i in layout.law)
        i_ff = [cs.start + i for i in layout.feedforward]
        a0 = idx(schema.applied[0])
        self.applied = slice(a0, a0 + len(schema.applied))
        self.i_sat, self.i_fault = idx("saturated"), idx("fault")
        self.tail = tuple(idx(name) for name, _ in TIMING_FIELDS)  # saturated, fault, lateness … log_ns
        self.i_timing = self.tail[2:-1]  # lateness … write_ns
        n_sim = len(schema.sim_fields)
        c0 = idx(schema.counts[0])
        self.sample_parts = (
            self.i_t,
            idx("seq"),
            slice(c0, c0 + len(schema.counts)),
            self.i_status,
            cs,
            n_sim,
            slice(len(schema.names) - n_sim, len(schema.names)),
        )
        # an open-loop run's law and feed-forward fields: its commands, then 0 (no feed-forward)
        law_ff = slice(i_law[0], i_law[0] + len(i_law) + len(i_ff))
        if list(range(law_ff.start, law_ff.stop)) != [*i_law, *i_ff]:
            raise ValueError(f"tick schema {schema.rig!r}: the law and feed-forward fields are not adjacent")
        self.command_parts = (self.i_cmd, law_ff, [0.0] * len(i_ff), self.applied)
        self.open_loop = open_loop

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
