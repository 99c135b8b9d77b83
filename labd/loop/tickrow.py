"""The tick record the loop hands to the log: one preallocated row in the run's schema order, refilled
each tick (logs/record.py defines the fields)."""

from __future__ import annotations

from typing import Any

from logs.record import TIMING_FIELDS, TickSchema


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
