"""``labd tune``: search the controller constants for the lowest tracking error over a set of scenarios,
with zero failures as a constraint, then report the winner against the baselines on held-out scenarios.

The search is Optuna's TPE sampler (seeded) in ask/tell form: a batch of candidates is asked for, every
candidate × scenario trial runs on the cluster, and each candidate is told its score — the mean (or
max) of the objective over the scenarios — and its constraint, the number of scenarios that failed.
A candidate with a failure is infeasible; the winner is the best feasible one. It is written as a
versioned parameter set of kind ``controller`` (``[dla]``, ``[observer]``, ``[antistiction]``) with the
study, its scenarios and its score as provenance; ``labd params use`` applies it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labd import __version__
from labd.config import LabConfig, load_config
from labd.core.errors import ConfigError
from labd.studies.engine import TrialCluster
from labd.studies.space import Distribution, Space, overrides_for
from labd.studies.spec import TuneSpec, base_config_path, load_tune, spec_digest
from labd.studies.sweep import forget_new_out_dir, prepare_out_dir, run_trials, trial_progress
from labd.studies.table import RESULTS_CSV, ResultsWriter, columns, write_table
from labd.studies.trial import FAILED, Trial, build_trials

#: the objective a candidate gets for a scenario that failed or gave no figure (it is infeasible anyway)
FAILED_SCORE = 1.0


@dataclass
class Candidate:
    number: int
    values: dict[str, Any]  # searched key -> value drawn (scale keys: the factor)
    overrides: list[str]
    score: float = math.nan
    failures: int = 0
    feasible: bool = False


@dataclass
class TuneResult:
    out_dir: Path
    candidates: list[Candidate]
    best: Candidate | None
    parameter_set: Path | None
    report: list[dict[str, Any]] = field(default_factory=list)  # rows of the held-out comparison
    interrupted: bool = False


def _suggest(trial: Any, key: str, d: Distribution) -> Any:
    kind = d.kind
    if kind == "uniform":
        lo, hi = d.uniform  # type: ignore[misc]
        return trial.suggest_float(key, lo, hi)
    if kind in ("log_uniform", "scale"):
        lo, hi = d.log_uniform if kind == "log_uniform" else d.scale  # type: ignore[misc]
        return trial.suggest_float(key, lo, hi, log=True)
    if kind == "int":
        lo, hi = d.int  # type: ignore[misc]
        return trial.suggest_int(key, lo, hi)
    return trial.suggest_categorical(key, d.choice)


def _scale_keys(space: Mapping[str, Distribution]) -> set[str]:
    return {k for k, d in space.items() if d.kind == "scale"}


def check_space(spec: TuneSpec, config_path: Path, spec_path: Path) -> None:
    """Each end of each dimension must give a config the schema accepts (before any trial)."""
    base = load_config(config_path).to_toml_dict()
    for key, d in spec.tune.space.items():
        ends = d.choice if d.kind == "choice" else list(getattr(d, d.kind))
        for value in ends or []:
            items, _ = overrides_for({key: value}, base, _scale_keys(spec.tune.space))
            try:
                load_config(config_path, items)
            except ConfigError as err:
                raise ConfigError(f"{spec_path}: tune.space.{key}: {value!r} is refused: {err}") from None


def _candidate_config(config_path: Path, overrides: Sequence[str]) -> LabConfig:
    return load_config(config_path, list(overrides))


def _constants(config: LabConfig) -> dict[str, dict[str, Any]]:
    """The controller constants a parameter set of kind ``controller`` holds."""
    dla = config.controller.dla
    return {
        "dla": {
            "lambda": list(dla.lambda_),
            "kdf": [list(r) for r in dla.kdf],
            "gamma": dla.gamma,
            "alpha1": dla.alpha1,
            "beta": dla.beta,
        },
        "observer": {"poles": list(config.observer.poles)},
        "antistiction": {"deadband_mps": config.antistiction.deadband_mps},
    }


class _Evaluator:
    """Runs a set of (label, overrides) against scenarios on the cluster; rows go to one CSV."""

    def __init__(
        self,
        spec: TuneSpec,
        config_path: Path,
        logs_dir: Path,
        cluster: TrialCluster,
        writer: ResultsWriter,
        all_rows: list[dict[str, Any]],
    ) -> None:
        self.spec = spec
        self.config_path = config_path
        self.logs_dir = logs_dir
        self.cluster = cluster
        self.writer = writer
        self.rows = all_rows
        self.next_index = 0

    def trials_for(self, label: str, extra: Sequence[str], scenarios: Space, prefix: str) -> list[Trial]:
        study = self.spec.study
        trials = build_trials(
            scenarios,
            config_path=self.config_path,
            logs_dir=self.logs_dir,
            metrics=sorted({*study.metrics, self.spec.tune.objective}),
            duration_s=study.duration_s,
            rate_hz=study.rate_hz,
            controller=study.controller,
            extra=extra,
            first_index=self.next_index,
            prefix=prefix,
            label=label,
        )
        self.next_index += len(trials)
        return trials

    def run(
        self, groups: list[tuple[str, list[Trial]]], advance: Callable[[bool], None]
    ) -> tuple[bool, dict[str, list[dict[str, Any]]]]:
        owner = {t.index: (label, s) for label, ts in groups for s, t in enumerate(ts)}
        out: dict[str, list[dict[str, Any]]] = {label: [] for label, _ in groups}

        def on_row(row: dict[str, Any]) -> None:
            label, scenario = owner[int(row["trial"])]
            row = {"candidate": label, "scenario": scenario, **row}
            self.writer.add(row)
            self.rows.append(row)
            out[label].append(row)
            advance(row.get("status") == FAILED)

        done = run_trials(
            [t for _, ts in groups for t in ts], self.cluster, on_row=on_row, tag=self.spec.study.name
        )
        return done, out


def score_of(rows: Sequence[Mapping[str, Any]], objective: str, aggregate: str) -> tuple[float, int]:
    """(score, failures): the aggregate of ``objective`` over the scenarios; a failure scores FAILED_SCORE.

    A scenario that failed, or gave no finite figure (None, NaN, ±inf), is a failure: a candidate whose
    objective cannot be measured must never win.
    """
    values = []
    failures = 0
    for r in rows:
        v = r.get(objective)
        if r.get("status") == FAILED or not isinstance(v, (int, float)) or not math.isfinite(v):
            failures += 1
            values.append(FAILED_SCORE)
        else:
            values.append(float(v))
    if not values:
        return math.nan, 0
    return (max(values) if aggregate == "max" else sum(values) / len(values)), failures


def run_tune(
    spec_path: str | Path,
    out: str | Path,
    *,
    address: str | None = None,
    workers: int | None = None,
    progress: bool = False,
    params_dir: Path | None = None,
) -> TuneResult:
    import optuna

    spec_path = Path(spec_path)
    out_dir = Path(out)
    spec, text = load_tune(spec_path)
    study = spec.study
    tune = spec.tune
    config_path = base_config_path(study, spec_path)
    check_space(spec, config_path, spec_path)
    base = load_config(config_path)
    base_data = base.to_toml_dict()
    scale = _scale_keys(tune.space)
    holdout = spec.holdout if spec.holdout is not None else spec.scenarios
    n_scen = len(spec.scenarios.points())
    n_hold = len(holdout.points())
    logs_dir = Path(study.logs) / study.name if study.logs else out_dir / "logs"
    # the baselines' trials are built now: a bad baseline or scenario value is refused before any trial
    baseline_overrides = {name: overrides_for(o, base_data)[0] for name, o in tune.baselines.items()}
    for name, items in baseline_overrides.items():
        build_trials(
            holdout, config_path=config_path, logs_dir=logs_dir, metrics=[], extra=items, prefix=name
        )
    build_trials(spec.scenarios, config_path=config_path, logs_dir=logs_dir, metrics=[])
    prepare_out_dir(out_dir, text, resume=False)

    searched = list(tune.space)
    metrics = sorted({*study.metrics, tune.objective})
    scen_keys = list(dict.fromkeys([*spec.scenarios.varied, *holdout.varied]))
    cols = ["candidate", "scenario", *columns(scen_keys, metrics)]
    all_rows: list[dict[str, Any]] = []
    writer = ResultsWriter(out_dir / RESULTS_CSV, cols)
    candidates: list[Candidate] = []
    interrupted = False
    total = tune.trials * n_scen + (len(tune.baselines) + 1) * n_hold

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # the constraint (failed scenarios, feasible at 0) is set on each trial before it is told
    sampler = optuna.samplers.TPESampler(seed=tune.seed, n_startup_trials=min(10, max(1, tune.trials // 3)))
    opt = optuna.create_study(direction="minimize", sampler=sampler, study_name=study.name)
    cluster = TrialCluster(workers or study.workers, address)
    try:
        cluster.__enter__()
    except BaseException:
        writer.close()
        (out_dir / RESULTS_CSV).unlink(missing_ok=True)
        forget_new_out_dir(out_dir)
        raise
    try:
        with closing(cluster), trial_progress(total, 0, progress, what="tune") as advance:
            ev = _Evaluator(spec, config_path, logs_dir, cluster, writer, all_rows)
            batch = tune.batch or (workers or study.workers)
            while len(candidates) < tune.trials and not interrupted:
                asked: list[tuple[Any, Candidate]] = []
                for _ in range(min(batch, tune.trials - len(candidates))):
                    ot = opt.ask()
                    values = {k: _suggest(ot, k, tune.space[k]) for k in searched}
                    items, _ = overrides_for(values, base_data, scale)
                    cand = Candidate(len(candidates) + len(asked), values, items)
                    asked.append((ot, cand))
                groups = []
                for ot, cand in asked:
                    label = f"c{cand.number:03d}"
                    try:
                        groups.append((label, ev.trials_for(label, cand.overrides, spec.scenarios, "search")))
                    except ConfigError as err:  # a combination the config refuses: infeasible, not fatal
                        cand.failures, cand.score = n_scen, FAILED_SCORE
                        ot.set_constraint("failures", n_scen)
                        ot.set_user_attr("refused", str(err))
                        opt.tell(ot, FAILED_SCORE)
                        candidates.append(cand)
                        for _ in range(n_scen):
                            advance(True)
                completed, by_label = ev.run(groups, advance)
                if not completed:
                    interrupted = True
                    break
                for ot, cand in asked:
                    label = f"c{cand.number:03d}"
                    if label not in by_label:
                        continue
                    cand.score, cand.failures = score_of(by_label[label], tune.objective, tune.aggregate)
                    cand.feasible = cand.failures == 0
                    ot.set_constraint("failures", cand.failures)
                    opt.tell(ot, cand.score)
                    candidates.append(cand)
            candidates.sort(key=lambda c: c.number)
            feasible = [c for c in candidates if c.feasible]
            best = min(feasible, key=lambda c: c.score) if feasible else None
            report: list[dict[str, Any]] = []
            if best is not None and not interrupted:
                contenders = {**baseline_overrides, "tuned": best.overrides}
                groups = [
                    (name, ev.trials_for(name, items, holdout, f"holdout-{name}"))
                    for name, items in contenders.items()
                ]
                completed, by_label = ev.run(groups, advance)
                interrupted = not completed
                if completed:
                    for name, _ in groups:
                        rows = by_label[name]
                        mean, failures = score_of(rows, tune.objective, "mean")
                        worst, _ = score_of(rows, tune.objective, "max")
                        report.append(
                            {
                                "constants": name,
                                "scenarios": len(rows),
                                f"mean_{tune.objective}": mean,
                                f"max_{tune.objective}": worst,
                                "failures": failures,
                            }
                        )
    finally:
        writer.close()
    write_table(out_dir, all_rows, cols)
    _write_candidates(out_dir / "candidates.csv", candidates, searched)
    result = TuneResult(out_dir, candidates, best, None, report, interrupted)
    if report:
        _write_report(out_dir / "report.csv", report)
    if best is not None and not interrupted:
        winner = _candidate_config(config_path, best.overrides)
        result.parameter_set = _write_parameter_set(
            params_dir or Path(base.params.dir), spec, spec_path, text, best, winner, report, n_scen, holdout
        )
    return result


def _write_candidates(path: Path, candidates: Sequence[Candidate], searched: Sequence[str]) -> None:
    rows = [
        {"trial": c.number, **{k: _cell(c.values[k]) for k in searched}, "score": c.score,
         "failures": c.failures, "feasible": c.feasible}
        for c in candidates
    ]  # fmt: skip
    path.unlink(missing_ok=True)
    w = ResultsWriter(path, ["trial", *searched, "score", "failures", "feasible"])
    for r in rows:
        w.add(r)
    w.close()


def _write_report(path: Path, report: Sequence[Mapping[str, Any]]) -> None:
    path.unlink(missing_ok=True)
    w = ResultsWriter(path, list(report[0]))
    for r in report:
        w.add(r)
    w.close()


def _cell(v: Any) -> Any:
    return json.dumps(v) if isinstance(v, list) else v


def _write_parameter_set(
    directory: Path,
    spec: TuneSpec,
    spec_path: Path,
    text: str,
    best: Candidate,
    winner: LabConfig,
    report: Sequence[Mapping[str, Any]],
    n_scenarios: int,
    holdout: Space,
) -> Path:
    from sysid.paramsets import write_set

    tune = spec.tune
    fit: dict[str, Any] = {
        "objective": tune.objective,
        "aggregate": tune.aggregate,
        "score": best.score,
        "failures": best.failures,
        "candidate": best.number,
        "searched": {k: _cell(v) for k, v in best.values.items()},
    }
    for row in report:
        fit[f"holdout_{row['constants']}"] = {k: v for k, v in row.items() if k != "constants"}
    provenance = {
        "study": spec.study.name,
        "spec": str(spec_path.resolve()),
        "spec_sha256_16": spec_digest(text),
        "config": str(base_config_path(spec.study, spec_path)),
        "duration_s": spec.study.duration_s,
        "candidates": tune.trials,
        "seed": tune.seed,
        "sampler": "optuna TPESampler (constraint: failures = 0)",
        "scenarios": n_scenarios,
        "scenario_space": json.dumps(spec.scenarios.model_dump(mode="json")),
        "holdout_space": json.dumps(holdout.model_dump(mode="json")),
        "labd_version": __version__,
    }
    return write_set(
        directory,
        kind="controller",
        method=f"labd tune: {tune.trials} candidates on {n_scenarios} scenarios ({tune.aggregate})",
        plant=None,
        friction=None,
        fit=fit,
        provenance=provenance,
        tables=_constants(winner),
    )
