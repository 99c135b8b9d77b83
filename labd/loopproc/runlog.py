"""The run log's lifecycle, owned by the loop process's owner: opened before anything moves, finished last.

The owner (not the loop process) starts each run's writer process, so that when the loop process dies
— even by kill -9 — the writer still gets the owner's summary and finishes a readable file with every
tick that was handed over through the run's :class:`~logs.ring.TickRing`.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labd.assembly import DESIGN, MACHINE, OBSERVER_KERNELS, OBSERVER_START, RECORD_LAW
from labd.core.errors import LabError, LogError
from labd.fingerprint import machine_fingerprint
from labd.loop.pacing import Pacing, loop_cpu
from labd.runs import ResolvedRun, RunResult, RunState
from logs.ring import TickRing, capacity_for
from logs.writer import WriterHandle, WriterResult, start_writer_process


@dataclass
class ActiveRun:
    """A run from submission until its log is closed: its ring, its writer and how it is going."""

    resolved: ResolvedRun
    ring: TickRing
    writer: WriterHandle
    state: RunState = RunState.STARTING
    started_wall: float = field(default_factory=time.time)
    done: threading.Event = field(default_factory=threading.Event)
    result: RunResult | None = None


def validate_controllers(resolved: ResolvedRun) -> str | None:
    """Build the run's pipeline once in the owner: a bad controller config fails before anything starts.

    Returns its design (controllers.design, as JSON) for the log. An open-loop run's law never runs, so
    its config is not refused here, but its observer does: its design is logged when it builds.
    """
    from labd.assembly import build_pipeline

    if resolved.kind.open_loop:
        try:
            return build_pipeline(resolved.config).design().to_json()
        except LabError:
            return None
    return build_pipeline(resolved.config).design().to_json()


def check_log_path(path: Path) -> None:
    """A clear LogError now, rather than a fault later, for a log path that cannot be written."""
    if path.exists() and path.is_dir():
        raise LogError(f"log path {path} is a directory")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise LogError(f"cannot create the log directory {parent}: {err}") from err
    if not os.access(parent, os.W_OK | os.X_OK):
        raise LogError(f"log directory {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise LogError(f"log file {path} exists and is not writable")


def run_metadata(resolved: ResolvedRun, backend_name: str, design: str | None = None) -> dict[str, Any]:
    """The facts about a run its log's ``labd`` metadata carries (``design``: the pipeline's, as JSON)."""
    spec = resolved.spec
    return {
        "run_id": resolved.run_id,
        "kind": resolved.kind.name,
        "backend": backend_name,
        "rate_hz": resolved.rate_hz,
        "duration_s": resolved.duration_s,
        "controller": None if resolved.kind.open_loop else resolved.config.controller.kind,
        "antistiction": resolved.config.antistiction.enabled,
        "on_blocks": spec.on_blocks,
        "overrides": list(spec.overrides),
        "label": spec.label,
        "started_by": spec.started_by,
        "profile": [list(s) for s in spec.profile.segments] if spec.profile is not None else None,
        OBSERVER_START: "run-rates",  # the observer started at the run's rates (labd.assembly)
        OBSERVER_KERNELS: "extended",  # the EKF ran its compiled tick where the rig has kernels
        RECORD_LAW: resolved.config.controller.kind,  # whose declared fields the control record holds
        **({DESIGN: design} if design is not None else {}),
        MACHINE: json.dumps(machine_fingerprint(), separators=(",", ":")),
        **{f"user.{k}": v for k, v in spec.metadata.items()},
    }


def open_run_log(
    resolved: ResolvedRun,
    *,
    backend_name: str,
    design: str | None = None,
    spawned: subprocess.Popen[bytes] | None = None,
) -> tuple[TickRing, WriterHandle]:
    """The run's hand-off ring and its MCAP writer process (started before anything moves); ``design``
    is the pipeline's (:func:`validate_controllers`); ``spawned`` a writer booted beforehand
    (:func:`logs.writer.spawn_writer`)."""
    check_log_path(resolved.log_path)
    ring = TickRing.create(capacity_for(resolved.rate_hz, resolved.config.loop.ring_seconds), resolved.schema)
    try:
        writer = start_writer_process(
            resolved.log_path,
            ring.name,
            metadata={
                k: json.dumps(v) if not isinstance(v, str) else v
                for k, v in run_metadata(resolved, backend_name, design).items()
            },
            config=resolved.config.to_toml_dict(),
            params=resolved.config.rig.plant.model_dump(mode="json"),
            expected_ticks=resolved.n_ticks,
            # the CPU a clock-paced loop takes (a fast run's loop is not pinned: nothing lost there)
            avoid_cpu=loop_cpu(resolved.config.loop.cpu, Pacing.HOST),
            spawned=spawned,
        )
    except BaseException:
        ring.close()
        ring.unlink()
        raise
    return ring, writer


def discard_run_log(ring: TickRing, writer: WriterHandle, path: Path) -> None:
    """A run that never started: stop its writer, remove its ring and its (empty) file."""
    with contextlib.suppress(Exception):
        writer.abort()
    ring.close()
    ring.unlink()
    with contextlib.suppress(OSError):
        path.unlink()


def close_run_log(active: ActiveRun, summary: dict[str, Any], state: RunState) -> RunResult:
    """Finish the writer with the summary (it drains the ring first); the run's result."""
    resolved = active.resolved
    summary["log"] = str(resolved.log_path)
    summary["status"] = state.value
    ticks_logged: int | None = None
    try:
        ticks_logged = finish_writer(active.writer, active.ring, summary)
    except LabError as err:
        summary["log_error"] = str(err)
    summary["ticks_logged"] = ticks_logged
    active.ring.close()
    active.ring.unlink()
    return RunResult(resolved.run_id, state, resolved.log_path, summary)


def finish_writer(writer: WriterHandle, ring: TickRing, summary: dict[str, Any]) -> int:
    """Tell the writer the run is over; it writes the summary metadata and closes the file."""
    ring.mark_producer_done()
    if writer.alive:
        try:
            result: WriterResult = writer.finish(summary)
            return result.ticks_logged
        except (ValueError, OSError) as err:  # its pipe closed under us: it has gone
            if writer.alive:
                raise LogError(f"the log writer did not take the finish request: {err}") from err
        except LogError:
            if writer.alive:
                raise
    # the writer has exited: it finished the log itself (its producer died first) or it died
    try:
        collected: WriterResult = writer.collect(10.0, raise_on_error=False)
    except (ValueError, OSError) as err:
        raise LogError(
            f"the log writer died before finishing {writer.path}: run `labd logs recover` on it ({err})"
        ) from err
    summary["log_note"] = "the writer finished the log by itself"
    return collected.ticks_logged
