"""``labd sweep``: every trial of a study on the cluster, the results table, the plots, resume.

The study directory holds ``study.toml`` (the spec it was started with), ``results.csv`` (appended as
trials finish), ``logs/`` (one MCAP per trial, unless the spec names shared storage) and ``plots/``.
``--resume`` runs only the trials the table does not have yet; a failed trial is finished, it is not
run again.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labd.core.errors import ConfigError
from labd.studies.engine import TrialCluster
from labd.studies.spec import base_config_path, load_sweep, spec_digest
from labd.studies.table import RESULTS_CSV, ResultsWriter, columns, read_rows, write_table
from labd.studies.trial import FAILED, Trial, build_trials, run_trial

STUDY_FILE = "study.toml"


@dataclass
class StudyRun:
    """How a study (or one batch of a tuning study) went."""

    out_dir: Path
    rows: list[dict[str, Any]]
    total: int
    ran: int  # trials run now (the rest were in the table already)
    interrupted: bool = False
    tables: list[Path] = field(default_factory=list)
    plots: list[Path] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return sum(1 for r in self.rows if r.get("status") == FAILED)


def prepare_out_dir(out: Path, spec_text: str, *, resume: bool) -> None:
    """Refuse an existing study directory without ``--resume``, or a resume of a different spec."""
    marker = out / STUDY_FILE
    if resume:
        if not marker.is_file():
            raise ConfigError(
                f"--resume: {out} holds no study ({STUDY_FILE} is missing); start it without --resume"
            )
        if spec_digest(marker.read_text(encoding="utf-8")) != spec_digest(spec_text):
            raise ConfigError(
                f"--resume: the spec differs from the one the study in {out} started with ({marker}); "
                "use a new --out for a changed study"
            )
        return
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(
            f"--out {out}: the directory exists and is not empty; give --resume to continue the study "
            "there, or a new directory"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
        marker.write_text(spec_text, encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"--out {out}: cannot write the study directory: {err.strerror or err}") from None


def forget_new_out_dir(out: Path) -> None:
    """Remove a study directory that holds nothing but its ``study.toml`` (the cluster never started)."""
    if out.is_dir() and [p.name for p in out.iterdir()] == [STUDY_FILE]:
        (out / STUDY_FILE).unlink()
        out.rmdir()


def failed_row(trial: Trial, err: BaseException) -> dict[str, Any]:
    """The row of a trial whose worker died or whose task raised."""
    row: dict[str, Any] = {"trial": trial.index, **trial.values, **{m: None for m in trial.metrics}}
    what = str(err).splitlines()[0] if str(err) else ""
    row.update(status=FAILED, fault=f"{type(err).__name__}: {what}".rstrip(": "), log="", wall_s=None)
    return row


def run_trials(
    trials: Sequence[Trial],
    cluster: TrialCluster,
    *,
    on_row: Callable[[dict[str, Any]], None],
    tag: str,
) -> bool:
    """Run ``trials`` on the cluster, handing each row to ``on_row`` as it finishes.

    Returns False if Ctrl-C stopped it (the trials in flight are cancelled, their rows are not written).
    """
    by_key = {f"{tag}-{t.index}-{secrets.token_hex(3)}": t for t in trials}
    futures = cluster.map(run_trial, by_key.values(), by_key.keys())
    try:
        for fut, row, err in cluster.as_completed(futures):
            on_row(row if err is None else failed_row(by_key[fut.key], err))
    except KeyboardInterrupt:
        cluster.cancel(futures)
        return False
    return True


@contextmanager
def trial_progress(
    total: int, done: int, enabled: bool, what: str = "trials"
) -> Iterator[Callable[[bool], None]]:
    """A rich progress bar on stderr; the callback advances it (True: the trial failed)."""
    if not enabled:
        yield lambda failed: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(
        TextColumn(f"[bold]{what}[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[failed]} failed"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    ) as bar:
        task = bar.add_task(what, total=total, completed=done, failed=0)
        n_failed = 0

        def advance(failed: bool) -> None:
            nonlocal n_failed
            n_failed += int(failed)
            bar.update(task, advance=1, failed=n_failed)

        yield advance


def run_sweep(
    spec_path: str | Path,
    out: str | Path,
    *,
    resume: bool = False,
    address: str | None = None,
    workers: int | None = None,
    progress: bool = False,
    plots: bool = True,
) -> StudyRun:
    """Run (or resume) the sweep in ``spec_path`` into ``out``. Every refusal comes before any trial."""
    spec_path = Path(spec_path)
    out_dir = Path(out)
    spec, text = load_sweep(spec_path)
    study = spec.study
    logs_dir = Path(study.logs) / study.name if study.logs else out_dir / "logs"
    trials = build_trials(
        spec,
        config_path=base_config_path(study, spec_path),
        logs_dir=logs_dir,
        metrics=study.metrics,
        duration_s=study.duration_s,
        rate_hz=study.rate_hz,
        controller=study.controller,
    )
    prepare_out_dir(out_dir, text, resume=resume)
    cols = columns(spec.varied, study.metrics)
    known = {int(r["trial"]): r for r in read_rows(out_dir / RESULTS_CSV)} if resume else {}
    rows = [known[t.index] for t in trials if t.index in known]
    todo = [t for t in trials if t.index not in known]
    completed = True
    if todo:
        cluster = TrialCluster(workers or study.workers, address)
        try:
            cluster.__enter__()
        except BaseException:
            if not resume:
                forget_new_out_dir(out_dir)
            raise
        with closing(cluster), trial_progress(len(trials), len(rows), progress) as advance:
            writer = ResultsWriter(out_dir / RESULTS_CSV, cols)

            def on_row(row: dict[str, Any]) -> None:
                writer.add(row)
                rows.append(row)
                advance(row.get("status") == FAILED)

            try:
                completed = run_trials(todo, cluster, on_row=on_row, tag=study.name)
            finally:
                writer.close()
    result = StudyRun(out_dir, rows, total=len(trials), ran=len(rows) - len(known), interrupted=not completed)
    result.tables = write_table(out_dir, rows, cols)
    if plots and rows:
        from labd.studies.plots import write_study_plots

        result.plots = write_study_plots(rows, spec.varied, study.metrics, out_dir / "plots")
    return result
