"""The tick record: one row per loop tick, the contract between the loop, the controllers and the log.

A rig's record layout is a :class:`TickSchema`: an ordered tuple of (name, numpy type) fields in three
parts — the sample the loop read (``t_ns``, ``seq``, one ``<sensor>_counts`` per sensor, ``status``),
the contiguous *control* block a :class:`~controllers.pipeline.ControlPipeline` fills (positions,
estimates, desired history, the DLA quantities, the commands), and the loop's safety and timing fields.
The schema comes from the rig that wrote the log (as in MCAP, a channel's schema is the writer's): its
field names follow the rig's axes and inputs, with units in the names (``_m``, ``_rad``, ``_mps``,
``_ns`` …). ``kd*``, ``s*``, ``u*``, ``f*`` and ``bound_*`` are the DLA quantities of thesis Chapter 2
((2.4), (2.20), (2.22), (2.35), Lemma 2.1) in SI units. Fields a controller does not have are 0.

:func:`schema_from_fields` rebuilds a schema from a field list (a log's protobuf descriptor), so a log
written by any version opens with the layout it was written with.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

#: the first and last fields of a record (fixed for every rig)
SAMPLE_HEAD: tuple[tuple[str, str], ...] = (
    ("t_ns", "i8"),  # tick time on the backend's clock, ns since the run started
    ("seq", "i8"),  # sample sequence number
)
SAMPLE_TAIL: tuple[tuple[str, str], ...] = (("status", "i8"),)  # hw.base.StatusFlags of the sample
TIMING_FIELDS: tuple[tuple[str, str], ...] = (
    ("saturated", "i8"),  # 1 when the clamp or slew limit changed a command
    ("fault", "i8"),  # labd fault code, 0 = none
    ("lateness_ns", "i8"),  # wake-up time minus deadline
    ("read_ns", "i8"),
    ("observe_ns", "i8"),
    ("control_ns", "i8"),
    ("write_ns", "i8"),
    ("log_ns", "i8"),  # hand-off of the previous tick's record
)

#: the schema version a log's metadata carries; version 1 is the layout of every labd log so far
SCHEMA_VERSION = 1


@dataclass(frozen=True)
class TickSchema:
    """One rig's tick layout. Hashable, so derived layouts (protobuf, MCAP records) are cached per schema."""

    fields: tuple[tuple[str, str], ...]
    #: names of the first and last field of the contiguous control block
    control_first: str
    control_last: str
    #: one ``<input>_applied`` field per actuator input (what the loop wrote)
    applied: tuple[str, ...]
    #: one ``<sensor>_counts`` field per sensor
    counts: tuple[str, ...]
    rig: str = ""
    version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        names = [n for n, _ in self.fields]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"tick schema {self.rig!r}: duplicate field names {dup}")
        for n, kind in self.fields:
            if kind not in ("i8", "f8") or not n.isidentifier():
                raise ValueError(f"tick schema {self.rig!r}: field {n!r} of type {kind!r} is not allowed")
        for n in (self.control_first, self.control_last, *self.applied, *self.counts):
            if n not in names:
                raise ValueError(f"tick schema {self.rig!r}: no field {n!r}")

    @cached_property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.fields)

    @cached_property
    def dtype(self) -> np.dtype:
        """The numpy layout of the shared-memory hand-off ring and of bulk reads."""
        return np.dtype(list(self.fields))

    def index(self, name: str) -> int:
        return self.names.index(name)

    @cached_property
    def control_slice(self) -> slice:
        return slice(self.index(self.control_first), self.index(self.control_last) + 1)

    @cached_property
    def control_fields(self) -> tuple[str, ...]:
        return self.names[self.control_slice]

    @cached_property
    def axes(self) -> tuple[str, ...]:
        """The axes' position fields: the control block's first fields, before the first estimate."""
        out = []
        for name in self.control_fields:
            if "_hat_" in name:
                break
            out.append(name)
        return tuple(out)

    @cached_property
    def inputs(self) -> tuple[str, ...]:
        """The inputs' field stems (``volts`` for the lab cart)."""
        return tuple(a.removesuffix("_applied") for a in self.applied)

    @cached_property
    def sim_fields(self) -> tuple[str, ...]:
        """What a simulator reports beside its sample (auxiliary states, the disturbance applied): the
        fields after the timing block, none in a log of a real rig or a run without them."""
        last = TIMING_FIELDS[-1][0]
        return self.names[self.index(last) + 1 :] if last in self.names else ()

    def control_index(self, name: str) -> int:
        """Index of a control field inside the pipeline's control record."""
        return self.control_fields.index(name)

    def to_json(self) -> str:
        return json.dumps(
            {
                "rig": self.rig,
                "version": self.version,
                "fields": [list(f) for f in self.fields],
                "control": [self.control_first, self.control_last],
                "applied": list(self.applied),
                "counts": list(self.counts),
            }
        )

    @classmethod
    def from_json(cls, text: str) -> TickSchema:
        d: dict[str, Any] = json.loads(text)
        return cls(
            fields=tuple((str(n), str(k)) for n, k in d["fields"]),
            control_first=d["control"][0],
            control_last=d["control"][1],
            applied=tuple(d["applied"]),
            counts=tuple(d["counts"]),
            rig=d.get("rig", ""),
            version=int(d.get("version", SCHEMA_VERSION)),
        )


def build_schema(
    *,
    rig: str,
    counts: Sequence[str],
    control: Sequence[tuple[str, str]],
    applied: Sequence[str],
    version: int = SCHEMA_VERSION,
    sim: Sequence[str] = (),
) -> TickSchema:
    """sample (t_ns, seq, counts…, status) + control block + applied commands + safety and timing, then
    the simulator's own float fields ``sim`` (:attr:`TickSchema.sim_fields`)."""
    fields = (
        SAMPLE_HEAD
        + tuple((c, "i8") for c in counts)
        + SAMPLE_TAIL
        + tuple(control)
        + tuple((a, "f8") for a in applied)
        + TIMING_FIELDS
        + tuple((f, "f8") for f in sim)
    )
    return TickSchema(
        fields=fields,
        control_first=control[0][0],
        control_last=control[-1][0],
        applied=tuple(applied),
        counts=tuple(counts),
        rig=rig,
        version=version,
    )


def schema_from_fields(fields: Sequence[tuple[str, str]], rig: str = "") -> TickSchema:
    """Rebuild a schema from a log's field list: counts sit between ``seq`` and ``status``, the control
    block runs from ``status`` to the first ``*_applied`` field, which precede ``saturated``."""
    names = [n for n, _ in fields]
    try:
        i_status, i_sat = names.index("status"), names.index("saturated")
    except ValueError as err:
        raise ValueError(f"not a labd tick layout (no {err.args[0].split()[0]} field)") from err
    counts = tuple(names[2:i_status])
    applied = tuple(n for n in names[i_status + 1 : i_sat] if n.endswith("_applied"))
    if not applied:
        raise ValueError("not a labd tick layout (no *_applied field before 'saturated')")
    first_applied = names.index(applied[0])
    return TickSchema(
        fields=tuple((str(n), str(k)) for n, k in fields),
        control_first=names[i_status + 1],
        control_last=names[first_applied - 1],
        applied=applied,
        counts=counts,
        rig=rig,
    )
