"""Run kinds: one registry (:mod:`labd.runkinds.registry`) and the kinds labd ships.

``trajectory`` (closed-loop tracking, :mod:`labd.runkinds.trajectory`); ``sysid_step`` and
``friction_ramp`` (open-loop identification runs on blocks, :mod:`labd.runkinds.sysid`).
"""

from labd.runkinds.registry import (
    OVERRIDABLE_SECTIONS,
    RUN_KIND_MODULES,
    AfterRun,
    RunContext,
    RunKind,
    RunRequestBase,
    load_run_kinds,
    register_run_kind,
    run_kind,
)

__all__ = [
    "OVERRIDABLE_SECTIONS",
    "RUN_KIND_MODULES",
    "AfterRun",
    "RunContext",
    "RunKind",
    "RunRequestBase",
    "load_run_kinds",
    "register_run_kind",
    "run_kind",
]
