"""One trial: a whole simulated run with its overrides, built in the driver and run on a worker.

The worker gets the trial's resolved config as plain data (parameter sets already applied, paths
absolute), so it reads nothing relative to its own working directory. It runs
:func:`labd.commands.run_cmd.run_trajectory` — the body of ``labd run trajectory`` — on the simulator in
fast mode: the same trial and ``labd run trajectory --config … --set … --duration … --fast`` give the
same numbers.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labd.config import LabConfig, load_config
from labd.core.errors import ConfigError, LabError
from labd.studies.space import Space, column_value, overrides_for

#: status of a trial that ran to its end / that faulted or could not run
OK = "ok"
FAILED = "failed"


@dataclass(frozen=True)
class Trial:
    """A trial as data: its number, the values in its row, the overrides, the config, the log path."""

    index: int
    values: dict[str, Any]  # varied key -> the value as applied (table cell)
    overrides: list[str]  # every --set item of this trial (fixed ones first)
    config: dict[str, Any]  # the resolved config (LabConfig.to_toml_dict)
    log: str  # absolute path of the trial's MCAP log
    duration_s: float | None = None
    rate_hz: float | None = None
    controller: str | None = None
    metrics: tuple[str, ...] = ()
    label: str = ""
    meta: dict[str, str] = field(default_factory=dict)


def build_trials(
    space: Space,
    *,
    config_path: Path,
    logs_dir: Path,
    metrics: Sequence[str],
    duration_s: float | None = None,
    rate_hz: float | None = None,
    controller: str | None = None,
    extra: Sequence[str] = (),
    first_index: int = 0,
    prefix: str = "trial",
    label: str = "",
) -> list[Trial]:
    """Every point of ``space`` as a trial, each config resolved now (a bad value stops the study here).

    ``extra`` overrides come before the space's (the constants of a tuning candidate, say).
    """
    fixed_overrides, _ = overrides_for(space.fixed, {})
    base = load_config(config_path, [*extra, *fixed_overrides])
    base_data = base.to_toml_dict()
    scale = space.scale_keys()
    trials: list[Trial] = []
    for n, point in enumerate(space.points()):
        index = first_index + n
        point_overrides, applied = overrides_for(point, base_data, scale)
        overrides = [*extra, *fixed_overrides, *point_overrides]
        try:
            config = load_config(config_path, overrides)
        except ConfigError as err:
            raise ConfigError(f"{prefix} {index} ({', '.join(point_overrides)}): {err}") from None
        values = {k: column_value(applied[k.split("[", 1)[0]]) if "[" not in k else point[k] for k in point}
        trials.append(
            Trial(
                index=index,
                values=values,
                overrides=overrides,
                config=_absolute_paths(config).to_toml_dict(),
                log=str((logs_dir / f"{prefix}-{index:04d}.mcap").resolve()),
                duration_s=duration_s,
                rate_hz=rate_hz,
                controller=controller,
                metrics=tuple(metrics),
                label=label or f"{prefix} {index}",
            )
        )
    return trials


def _absolute_paths(config: LabConfig) -> LabConfig:
    """Relative directories resolved against the driver's working directory (workers run elsewhere)."""
    data = config.to_toml_dict()
    data["log"]["dir"] = str(Path(config.log.dir).resolve())
    data["params"]["dir"] = str(Path(config.params.dir).resolve())
    if config.trajectory.csv_path:
        data["trajectory"]["csv_path"] = str(Path(config.trajectory.csv_path).resolve())
    return load_config(base=data)


def run_trial(trial: Trial) -> dict[str, Any]:
    """Run one trial (on a worker) and return its row: metrics, status, fault, log, wall time.

    A run that faults is a failed trial with its fault; an error that stops the run is too. Neither
    raises: one trial never stops a study.
    """
    from labd.commands.run_cmd import run_trajectory
    from labd.runs import RunSpec, RunState

    t0 = time.perf_counter()
    row: dict[str, Any] = {"trial": trial.index, **trial.values}
    row.update({m: None for m in trial.metrics})
    Path(trial.log).unlink(missing_ok=True)  # what an interrupted attempt left
    try:
        config = load_config(base=trial.config)
        spec = RunSpec(
            kind="trajectory",
            duration_s=trial.duration_s,
            rate_hz=trial.rate_hz,
            controller=trial.controller,
            realtime=False,
            out=Path(trial.log),
            label=trial.label,
            metadata=dict(trial.meta),
        )
        result = run_trajectory(config, spec, "sim")
    except LabError as err:
        row.update(status=FAILED, fault=str(err), log="", wall_s=time.perf_counter() - t0, worker=_worker())
        return row
    except Exception as err:  # a trial must not stop the study: record what went wrong
        row.update(
            status=FAILED,
            fault=f"{type(err).__name__}: {err}",
            log="",
            wall_s=time.perf_counter() - t0,
            worker=_worker(),
        )
        return row
    summary = result.summary
    for m in trial.metrics:
        row[m] = summary.get(m)
    row["status"] = OK if result.state is RunState.DONE else FAILED
    row["fault"] = fault_text(summary) if row["status"] == FAILED else ""
    row["log"] = str(result.log_path) if result.log_path is not None else ""
    row["wall_s"] = time.perf_counter() - t0
    row["worker"] = _worker()
    return row


def _worker() -> str:
    """Which process ran the trial: ``host:pid``."""
    return f"{socket.gethostname()}:{os.getpid()}"


def fault_text(summary: Mapping[str, Any]) -> str:
    """The run's faults as one line (``name: message; …``), or how it ended."""
    faults = summary.get("faults") or []
    parts = [f"{f.get('name')}: {f.get('message')}" if isinstance(f, dict) else str(f) for f in faults]
    return "; ".join(parts) or str(summary.get("stop_reason") or summary.get("status") or "failed")
