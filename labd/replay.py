"""Offline replay: put a logged run back through the same observer and controller code.

The application's side of a log (:mod:`logs` reads and writes the format): the run kinds say which
ticks the law ran on, and the run summary's keys come from :mod:`labd.runs`.

:func:`rerun` builds a fresh :class:`~controllers.pipeline.ControlPipeline` from the config the run
logged (plus optional ``--set`` overrides) and feeds it, tick by tick, exactly what the loop fed the
live one: the logged raw encoder counts, the previous tick's applied volts (``prev_applied_volts``)
and the tick time ``t_ns · 1e-9``. With nothing changed the recomputed CONTROL_FIELDS are bit-identical
to the logged ones (the pipeline is pure and deterministic), which checks that the log, the config and
the code agree. With overrides it answers "what would the controller have commanded with these
constants, on these measurements" — an open-loop question: the plant does not react to the new
commands.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers.design import Design
from labd.config import LabConfig, apply_override, validate_logged_config
from labd.core.errors import ConfigError, ControllerFault, LogError
from labd.fingerprint import fingerprint_differences, machine_fingerprint, parse_fingerprint
from labd.runkinds import run_kind
from labd.runs import SUMMARY_KEYS
from logs.reader import RunLog

#: a rerun whose design was recomputed on a machine that rounds differently differs from the log by
#: rounding carried through the run: at most this fraction of each field's logged scale
ROUNDING_REL = 1e-6


@dataclass
class RerunResult:
    """What a rerun found: the largest difference from the logged outputs, field by field."""

    ticks: int
    law_ticks: int  # ticks where the law ran (closed-loop ticks without a fault)
    max_abs_diff: float  # over every compared field and tick
    exact: bool  # every compared value bit-identical
    field_max_abs_diff: dict[str, float]
    first_mismatch_tick: int | None
    overrides: list[str]
    open_loop: bool
    controller: str
    seconds: float  # wall time of the rerun
    stopped_early: str | None = None  # a ControllerFault the rerun hit (with overrides)
    records: np.ndarray = field(repr=False, default_factory=lambda: np.empty(0))
    #: "recorded": built from the log's design products; "recomputed": designed again on this machine
    design: str = "recorded"
    design_note: str = ""  # why it was recomputed
    #: how this machine's fingerprint differs from the log's ([] when they match)
    machine_differences: list[str] = field(default_factory=list)
    #: per field, max |rerun − logged| / max |logged| over the compared ticks
    field_max_rel_diff: dict[str, float] = field(default_factory=dict)

    @property
    def exact_expected(self) -> bool:
        """Whether every field must be bit-exact here: the log's machine fingerprint matches this one (its
        BLAS/LAPACK kernels round alike). On another machine the carts' reruns from a recorded design are
        bit-exact too (their tick is plain floats), but a tick on numpy products rounds by CPU."""
        return not self.machine_differences

    @property
    def within_rounding(self) -> bool:
        """Every compared field within :data:`ROUNDING_REL` of its logged scale (a design recomputed on
        another machine's BLAS/LAPACK differs by rounding, not more)."""
        return all(d <= ROUNDING_REL for d in self.field_max_rel_diff.values())

    @property
    def ticks_per_s(self) -> float:
        return self.ticks / self.seconds if self.seconds > 0 else float("inf")

    def volts_cmd_change(self, logged: np.ndarray) -> dict[str, float]:
        """How much the recomputed command differs from the logged one (law ticks only)."""
        mask = _law_mask(logged, self.open_loop)[: len(self.records)]
        if not mask.any():
            return {"max_abs_v": 0.0, "rms_v": 0.0}
        d = self.records["volts_cmd"][mask] - logged["volts_cmd"][: len(self.records)][mask]
        return {"max_abs_v": float(np.max(np.abs(d))), "rms_v": float(np.sqrt(np.mean(d * d)))}

    def as_dict(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "law_ticks": self.law_ticks,
            "max_abs_diff": self.max_abs_diff,
            "exact": self.exact,
            "field_max_abs_diff": self.field_max_abs_diff,
            "first_mismatch_tick": self.first_mismatch_tick,
            "overrides": self.overrides,
            "open_loop": self.open_loop,
            "controller": self.controller,
            "ticks_per_s": self.ticks_per_s,
            "stopped_early": self.stopped_early,
            "design": self.design,
            "design_note": self.design_note,
            "machine_differences": self.machine_differences,
            "exact_expected": self.exact_expected,
            "field_max_rel_diff": self.field_max_rel_diff,
            "within_rounding": self.within_rounding,
        }


def logged_config(log: RunLog, overrides: Sequence[str] = ()) -> LabConfig:
    """The config the run logged, validated, with ``section.key=value`` overrides applied."""
    raw = log.config
    if not raw:
        raise LogError(f"{log.path} has no logged config: it cannot be rerun")
    raw = _deep_copy(raw)
    for item in overrides:
        apply_override(raw, item)
    return validate_logged_config(raw, where=f"{log.path} (logged config)")


def _law_mask(ticks: np.ndarray, open_loop: bool) -> np.ndarray:
    if open_loop:
        return np.zeros(len(ticks), dtype=bool)
    return np.asarray(ticks["fault"] == 0)


def rerun(
    log: RunLog,
    overrides: Sequence[str] = (),
    *,
    progress: Callable[[int, int], None] | None = None,
) -> RerunResult:
    """Feed the logged counts and applied volts through a fresh pipeline; compare with the log.

    A supervised plugin run replays the plugin's logged answers (its code is not needed); the
    supervisor's decisions are recomputed, with any overrides (another margin, rho, dwell…)."""
    from labd.assembly import DESIGN, MACHINE, OBSERVER_KERNELS, OBSERVER_START, build_pipeline, rig_model

    md = log.run_metadata
    implied: list[str] = []
    asked = logged_config(log, overrides)
    if OBSERVER_START not in md and asked.observer.initial_rates is None:
        # a log written before observers started at the run's rates: its observer started at rest
        implied.append(f"observer.initial_rates={[0.0] * rig_model(asked).n}")
    compiled_asked = any(o.startswith("observer.extended.compiled") for o in overrides)
    if "extended" not in md.get(OBSERVER_KERNELS, "").split(",") and not compiled_asked:
        implied.append("observer.extended.compiled=false")  # it ran the numpy EKF: rerun that one
    config = logged_config(log, [*overrides, *implied])
    kind = md.get("kind", "trajectory")
    open_loop = _is_open_loop(kind)
    controller = md.get("controller")
    controller = None if controller in (None, "", "null", "None") else controller.strip('"')
    antistiction = _bool_or_none(md.get("antistiction"))
    ticks = log.ticks()
    kind_run = controller or config.controller.kind
    replayed = None if open_loop else _replayed_candidate(ticks, log.schema, kind_run)

    def build(cfg: LabConfig) -> Any:
        return build_pipeline(
            cfg, controller=None if open_loop else controller, antistiction=antistiction, candidate=replayed
        )

    def design_without_overrides() -> Any:
        base = build(logged_config(log, implied))
        try:
            return base.design()
        finally:
            base.close()

    pipeline = build(config)
    try:
        design, design_note = _use_logged_design(
            pipeline, md.get(DESIGN), design_without_overrides if overrides else lambda: None
        )
        differences = fingerprint_differences(parse_fingerprint(md.get(MACHINE)), machine_fingerprint())
        return _rerun(
            log, pipeline, config, ticks, open_loop, overrides, replayed, progress,
            (design, design_note, differences), None if open_loop else controller,
        )  # fmt: skip
    finally:
        pipeline.close()


def _replayed_candidate(ticks: np.ndarray, schema: Any, kind: str) -> Any:
    """A supervised plugin run's logged answers, to stand in for the plugin (None for other runs)."""
    from controllers import registry
    from controllers.simplex import ReplayedCandidate

    names = schema.names
    if "supervisor_reason" not in names or registry.is_builtin(kind):
        return None
    answers = np.stack([ticks[f"candidate_{u.removesuffix('_applied')}"] for u in schema.applied], axis=1)
    return ReplayedCandidate(kind, answers.tolist(), ticks["supervisor_reason"].tolist())


def _rerun(
    log: RunLog,
    pipeline: Any,
    config: LabConfig,
    ticks: np.ndarray,
    open_loop: bool,
    overrides: Sequence[str],
    replayed: Any,
    progress: Callable[[int, int], None] | None,
    provenance: tuple[str, str, list[str]],
    kind: str | None = None,
) -> RerunResult:
    from labd.assembly import schema_for

    design, design_note, differences = provenance
    schema = log.schema
    # the new pipeline's record layout (its law's declared fields); an older log's law wrote the DLA's
    # fields whatever it was (0 where it had none): only the fields both layouts have are compared
    names = schema_for(config, kind).control_fields
    n = len(ticks)
    law = _law_mask(ticks, open_loop)
    out = ticks.copy()
    control_out = np.empty((n, len(names)), dtype=np.float64)
    counts = np.stack([ticks[c] for c in schema.counts], axis=1).tolist()
    applied = np.stack([ticks[a] for a in schema.applied], axis=1).tolist()
    t_ns = ticks["t_ns"].tolist()
    law_list = law.tolist()
    record = pipeline.record
    observe = pipeline.observe
    control = pipeline.control
    lay = pipeline.layout
    exact_states = bool(config.sim.exact_states) and config.backend == "sim"
    if exact_states:  # the law saw the plant's true state: it is logged as the measured q and q̇ estimate
        q_log = np.stack([ticks[names[i]] for i in lay.position], axis=1).tolist()
        dq_log = np.stack([ticks[names[i]] for i in lay.rate_estimate], axis=1).tolist()
    stopped: str | None = None
    t0 = time.perf_counter()
    prev = [0.0] * pipeline.m
    done = 0
    step = max(1, n // 100)
    for k in range(n):
        if exact_states:
            pipeline.observe_state(q_log[k], dq_log[k])
        else:
            observe(counts[k], prev)
        if law_list[k]:
            if replayed is not None:
                replayed.k = k
            try:
                control(t_ns[k] * 1e-9)  # the loop's t_s = t_ns * 1e-9 with t_ns an int
            except ControllerFault as err:
                stopped = f"tick {k} (t = {t_ns[k] * 1e-9:.4f} s): {err}"
                control_out[k] = record
                done = k + 1
                break
        control_out[k] = record
        prev = applied[k]
        done = k + 1
        if progress is not None and k % step == 0:
            progress(k, n)
    seconds = time.perf_counter() - t0
    if progress is not None:
        progress(done, n)
    out = out[:done]
    logged_names = set(schema.names)
    for j, name in enumerate(names):
        if name in logged_names:
            out[name] = control_out[:done, j]
    observer_fields = {names[i] for i in (*range(lay.rate_estimate[-1] + 1), *lay.extra)}  # d̂: every tick
    compared = [nm for nm in names if nm in logged_names]
    field_diff, exact, first, rel = _compare(ticks[:done], out, law[:done], compared, observer_fields)
    return RerunResult(
        ticks=done,
        law_ticks=int(law[:done].sum()),
        max_abs_diff=max(field_diff.values()) if field_diff else 0.0,
        exact=exact,
        field_max_abs_diff=field_diff,
        first_mismatch_tick=first,
        overrides=list(overrides),
        open_loop=open_loop,
        controller=pipeline.controller_name if not open_loop else "open-loop",
        seconds=seconds,
        stopped_early=stopped,
        records=out,
        design=design,
        design_note=design_note,
        machine_differences=differences,
        field_max_rel_diff=rel,
    )


def _use_logged_design(
    pipeline: Any, text: str | None, unchanged: Callable[[], Design | None]
) -> tuple[str, str]:
    """Build ``pipeline`` from the log's design when it has one the overrides leave alone.

    ``unchanged()`` is this machine's design of the logged config without the overrides (None: no
    overrides); when the overrides change it, the design is this machine's, recomputed. Returns
    ("recorded" | "recomputed", why it was recomputed).
    """
    if not text:
        return "recomputed", (
            "the log records no design (written before designs were logged): recomputed on this machine, "
            "so the rerun is bit-exact only where BLAS/LAPACK round as on the machine that wrote it"
        )
    try:
        recorded = Design.from_json(text)
    except ValueError as err:
        return "recomputed", f"the logged design is unreadable ({err}): recomputed on this machine"
    base = unchanged()
    if base is not None and not base.same_as(pipeline.design()):
        return "recomputed", "the overrides change the design: recomputed on this machine"
    try:
        pipeline.use_design(recorded)
    except ValueError as err:
        return "recomputed", f"the logged design does not fit this pipeline ({err}): recomputed here"
    return "recorded", ""


def _compare(
    logged: np.ndarray,
    new: np.ndarray,
    law: np.ndarray,
    fields: Sequence[str],
    observer_fields: set[str],
) -> tuple[dict[str, float], bool, int | None, dict[str, float]]:
    """Field by field; the observer's fields on every tick, the law's where the law ran. Returns the
    largest absolute differences, whether all are bit-identical, the first differing tick, and the
    largest differences relative to each field's logged scale (max |logged|)."""
    diffs: dict[str, float] = {}
    rel: dict[str, float] = {}
    exact = True
    first: int | None = None
    for name in fields:
        a = logged[name]
        b = new[name]
        rows = np.ones(len(a), dtype=bool) if name in observer_fields else law
        if not rows.any():
            continue
        a, b = a[rows], b[rows]
        same = a.view(np.uint64) == b.view(np.uint64)
        if not same.all():
            exact = False
            idx = int(np.flatnonzero(rows)[np.argmin(same)])
            first = idx if first is None else min(first, idx)
        with np.errstate(invalid="ignore"):
            d = np.abs(a - b)
        d = np.where(same, 0.0, d)
        diffs[name] = float(np.nanmax(d)) if np.isfinite(d).any() else float("inf")
        if np.isnan(d).any():
            diffs[name] = float("inf")
        with np.errstate(invalid="ignore"):
            scale = float(np.nanmax(np.abs(a))) if np.isfinite(a).any() else 0.0
        rel[name] = 0.0 if diffs[name] == 0.0 else (diffs[name] / scale if scale > 0 else float("inf"))
    return diffs, exact, first, rel


def _is_open_loop(kind: str) -> bool:
    try:
        return run_kind(kind).open_loop
    except ConfigError:  # a kind this labd does not know: its ticks are compared as closed-loop ones
        return False


def _bool_or_none(text: str | None) -> bool | None:
    if text is None:
        return None
    t = text.strip().lower()
    if t in ("true", "1"):
        return True
    if t in ("false", "0"):
        return False
    return None


def _deep_copy(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _deep_copy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_deep_copy(v) for v in obj]
    return obj


def run_summary_rows(log: RunLog) -> list[tuple[str, str]]:
    """The run summary as (key, value) text rows, most useful first."""
    s = log.summary
    order = [*SUMMARY_KEYS[:3], "log_status", *SUMMARY_KEYS[3:]]
    keys = [k for k in order if k in s] + sorted(k for k in s if k not in order)
    return [(k, _fmt(s[k])) for k in keys]


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


__all__ = [
    "ROUNDING_REL",
    "RerunResult",
    "logged_config",
    "rerun",
    "run_summary_rows",
]
