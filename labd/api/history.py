"""The daemon's run history: what it remembers about each run, and the runs logged before it started."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from labd.core.errors import LabError, UnsafeFileError
from labd.core.safefiles import is_regular, regular_files
from labd.runs import RunState
from logs.reader import open_log

log = logging.getLogger("labd.api")

#: what a run's log file is (see RunRecord.log_state)
LogState = Literal["complete", "recovered", "truncated", "missing", "pending"]


@dataclass
class RunRecord:
    """What the daemon remembers about one run."""

    run_id: str
    kind: str
    state: RunState
    created_at: float
    duration_s: float
    rate_hz: float
    request: dict[str, Any]
    log_path: Path | None = None
    ended_at: float | None = None
    error: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    analysis: dict[str, Any] | None = None  # the kind's after_run result (None: none, or pending)
    analysis_pending: bool = False
    log_unreadable: bool = False  # found at start-up but it would not open (truncated, not labd's)
    started_by: str = ""  # the user who started it ('' for runs logged before users)
    rig: str = ""  # the rig model
    controller: str = ""  # the control law ('' for open-loop kinds)
    label: str = ""

    @property
    def log_state(self) -> LogState:
        """``complete`` (the writer finished it), ``recovered`` (rebuilt by ``labd logs recover``),
        ``truncated`` (its writer failed or died: the file lacks ticks or its index), ``missing``, or
        ``pending`` while the run is still going."""
        if not self.state.finished:
            return "pending"
        if self.log_path is None or not is_regular(self.log_path):  # a link or FIFO is no log
            return "missing"
        summary = self.summary
        if summary.get("log_status") == "recovered" or summary.get("status") == "recovered":
            return "recovered"
        if self.log_unreadable or summary.get("log_error"):
            return "truncated"
        ticks, logged = summary.get("ticks"), summary.get("ticks_logged")
        if "ticks_logged" in summary and (logged is None or (isinstance(ticks, int) and logged < ticks)):
            return "truncated"
        return "complete"

    @property
    def log_available(self) -> bool:
        """The log is complete: every tick, the summary and the index, as the writer finished it."""
        return self.log_state == "complete"


def log_root(log_path: Path, log_dir: str | Path) -> Path | None:
    """The folder a run's log is opened in: ``log.dir`` for the daemon's own logs (no link below it)."""
    root = Path(log_dir)
    return root if log_path.parent == root else None


def format_fault(fault: dict[str, Any]) -> str:
    """``estop: e-stop requested (t = 1.234 s)`` from a LoopStatus fault dict."""
    name = fault.get("name", "fault")
    message = fault.get("message", "")
    t_s = fault.get("t_s")
    when = f" (t = {t_s:.3f} s)" if isinstance(t_s, float) and t_s > 0 else ""
    return f"{name}: {message}{when}" if message else f"{name}{when}"


def load_history(log_dir: Path, max_runs: int | None, *, warn: bool = True) -> list[RunRecord]:
    """Runs logged before this daemon started: the newest ``max_runs`` logs of ``log_dir`` (None: all),
    oldest first.

    Only regular files directly in ``log_dir`` count: a link, FIFO or device named ``*.mcap`` is
    skipped (one warning line for all of them, unless ``warn`` is false: the catalogue's reindex reads
    the folder the daemon's start-up already warned about) and never listed.
    """
    records: list[RunRecord] = []
    try:
        paths, skipped = regular_files(log_dir, ".mcap")
    except OSError:
        return records
    if skipped and warn:
        more = f" and {len(skipped) - 5} more" if len(skipped) > 5 else ""
        log.warning(
            "log.dir: skipped %d *.mcap entr%s that %s not regular files (never listed): %s%s",
            len(skipped), "y" if len(skipped) == 1 else "ies", "is" if len(skipped) == 1 else "are",
            ", ".join(skipped[:5]), more,
        )  # fmt: skip
    for path in paths if max_runs is None else paths[-max_runs:]:
        try:
            run_log = open_log(path, root=log_dir)
            meta, summary = run_log.run_metadata, run_log.summary
            rig = str((run_log.config.get("rig") or {}).get("model", ""))
            error = None
        except (LabError, OSError, ValueError) as err:
            if isinstance(err.__cause__, UnsafeFileError):  # replaced by a link or FIFO since the listing
                log.warning("log.dir: skipped %s (never listed): %s", path.name[:60], err.__cause__)
                continue
            meta, summary, rig, error = {}, {}, "", str(err)
            unreadable = True
        else:
            unreadable = False
        status = str(summary.get("status", "failed"))
        state = RunState(status) if status in {s.value for s in RunState} else RunState.FAILED
        try:
            mtime = path.lstat().st_mtime
        except OSError:  # removed meanwhile
            continue
        start_ns = meta.get("run_start_unix_ns", "")
        record = RunRecord(
            run_id=str(meta.get("run_id", path.stem)),
            kind=str(meta.get("kind", "unknown")),
            state=state if state.finished else RunState.FAILED,
            created_at=int(start_ns) / 1e9 if start_ns.isdigit() else mtime,
            duration_s=_float(summary.get("planned_duration_s", meta.get("duration_s")), 0.0),
            rate_hz=_float(summary.get("rate_hz", meta.get("rate_hz")), 0.0),
            request={},
            log_path=path,
            ended_at=mtime,
            error=error,
            summary=dict(summary),
            log_unreadable=unreadable,
            started_by=str(meta.get("started_by", "")),
            rig=rig,
            controller=_text(meta.get("controller")),
            label=str(meta.get("label", "")),
        )
        if state is not RunState.DONE and record.error is None:
            faults = [f for f in summary.get("faults") or [] if isinstance(f, dict)]
            # a run whose owner was killed ends with the writer's own summary: the loop's verdict (an
            # owner_died fault) when it got that far, and the writer's reason, which names who went away
            said = "; ".join(format_fault(f) for f in faults) or summary.get("stop_reason")
            reason = summary.get("reason")
            record.error = (
                "; ".join(str(part) for part in (said, reason) if part)
                or f"the run did not finish (its log says {status!r})"
            )
        records.append(record)
    return records


def _text(value: Any) -> str:
    """A metadata value as text; JSON ``null`` (an open-loop run's controller) is empty."""
    return "" if value in (None, "null") else str(value).strip('"')


def _float(value: Any, default: float) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return default
