"""One run in the calling process, without the loop process: what ``labd run trajectory --fast`` uses."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from typing import Any

from labd.assembly import live_fields_for
from labd.config import LabConfig, backend_setup
from labd.loop import LoopControl, execute_run
from labd.loopproc.runlog import ActiveRun, close_run_log, discard_run_log, open_run_log, validate_controllers
from labd.runs import RunResult, RunSpec, resolve_run
from logs.writer import discard_spawned, spawn_writer


def run_in_process(
    config: LabConfig,
    spec: RunSpec,
    backend_name: str | None = None,
    *,
    backend: Any | None = None,
    control: LoopControl | None = None,
    on_armed: Callable[[dict[str, Any]], None] | None = None,
    spawned: subprocess.Popen[bytes] | None = None,
) -> RunResult:
    """Run one run in this process (its own writer process still writes the log); 0 V on every exit.

    ``labd run trajectory --fast`` uses this: a simulated-clock run needs no isolation from an API, and
    skipping the loop process saves its start-up. ``backend`` may be a ready instance (tests);
    ``spawned``: a writer process already booting (logs.writer.spawn_writer), which this call owns.
    """
    from hw.registry import open_backend

    # the log writer's interpreter boots on another CPU meanwhile: building the run and loading its
    # compiled kernels take about as long, so the first tick comes that much sooner
    spawned = spawn_writer() if spawned is None else spawned
    try:
        name = backend_name or config.backend
        resolved = resolve_run(config, spec)
        design = validate_controllers(resolved)
        own_backend = backend is None
        bk = open_backend(name, backend_setup(resolved.config)) if backend is None else backend
    except BaseException:
        discard_spawned(spawned)
        raise
    try:
        try:
            ring, writer = open_run_log(
                resolved, backend_name=getattr(bk, "name", name), design=design, spawned=spawned
            )
        except BaseException:
            discard_spawned(spawned)  # refused before the writer was told its run (or killed since)
            raise
        active = ActiveRun(resolved, ring, writer)
        ctl = control if control is not None else LoopControl(live_fields=live_fields_for(resolved.config))
        try:
            outcome = execute_run(resolved, bk, ring, ctl, on_armed=on_armed)
        except BaseException:
            discard_run_log(ring, writer, resolved.log_path)
            raise
        return close_run_log(active, dict(outcome.summary), outcome.state)
    finally:
        if own_backend:
            bk.close()
