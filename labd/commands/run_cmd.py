"""``labd run trajectory``: one trajectory run on the configured rig, with a progress bar and a summary.

Fast runs (simulated clock) execute the loop in this process: nothing competes with it here, and it
saves starting the loop process (≈1 s). Real-time runs start a one-shot :class:`~labd.loopproc.LoopProcess`,
so the loop has a process of its own while this one draws the progress bar. The run machinery (config,
loop, run manager) is imported when the command runs, not when ``labd`` builds its parser.
"""

from __future__ import annotations

import argparse
import gc
import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labd.cli_common import add_config_args, config_from_args
from labd.core.errors import ConfigError

if TYPE_CHECKING:
    from labd.loop import LoopControl
    from labd.runs import RunResult, RunSpec

#: runs shorter than this (wall-clock estimate, s) get no progress bar
PROGRESS_MIN_S = 3.0


def register(sub: Any) -> None:
    run = sub.add_parser("run", help="run an experiment on the rig (trajectory)")
    run_sub = run.add_subparsers(dest="run_command", metavar="KIND", required=True)
    traj = run_sub.add_parser(
        "trajectory",
        help="track the configured desired trajectory while balancing the pendulum",
        description="Run one closed-loop trajectory run and print its summary.",
    )
    add_config_args(traj)
    traj.add_argument("--backend", metavar="NAME", help="hardware backend (default: the config's)")
    traj.add_argument(
        "--controller",
        metavar="NAME|FILE.py:CLASS",
        help="control law: a built-in or installed plugin's name (`labd controllers`), or a local file's "
        "controllers.plugin.ControllerPlugin subclass (simulated-clock runs)",
    )
    traj.add_argument("--no-antistiction", action="store_true", help="switch the friction feed-forward off")
    traj.add_argument("--duration", type=float, metavar="S", help="run length, s (default: loop.duration_s)")
    traj.add_argument("--rate", type=float, metavar="HZ", help="tick rate, Hz (default: loop.rate_hz)")
    pace = traj.add_mutually_exclusive_group()
    pace.add_argument("--realtime", action="store_true", help="pace by the host clock (the sim in real time)")
    pace.add_argument("--fast", action="store_true", help="simulated clock, as fast as the CPU allows")
    traj.add_argument("--out", metavar="FILE.mcap", help="log file (default: <log.dir>/<run id>.mcap)")
    traj.add_argument("--plots", metavar="DIR", help="also write the run's plots (PNG) into DIR")
    traj.add_argument("--label", default="", help="a free-text label stored with the run")
    traj.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    traj.set_defaults(func=_run_trajectory)


def _spec_from_args(args: argparse.Namespace) -> RunSpec:
    from labd.runs import RunSpec

    realtime: bool | None = True if args.realtime else (False if args.fast else None)
    return RunSpec(
        kind="trajectory",
        duration_s=args.duration,
        rate_hz=args.rate,
        controller=args.controller,
        antistiction=False if args.no_antistiction else None,
        realtime=realtime,
        out=Path(args.out) if args.out else None,
        label=args.label,
    )


def _run_trajectory(args: argparse.Namespace) -> int:
    return _run_command(args)


@contextmanager
def _start_uncollected() -> Iterator[None]:
    """No cyclic garbage collection while the command imports and checks (numpy, numba, scipy, the config
    models: some 300 k objects, which each of the collector's full passes would rescan, a tenth of a fast
    run's start); :func:`_run_here` then freezes them, so the loop's own collection before arming skips
    them too. A one-shot command keeps its few cyclic leftovers instead.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _run_command(args: argparse.Namespace) -> int:
    # a fast run's log writer boots on the other CPU while this process imports and builds the run
    # (its interpreter and numpy take about as long as the build alone: it would be waited for)
    spawned = _spawn_writer() if args.fast else None
    try:
        with _start_uncollected():
            config, spec, backend_name = _checked(args)
    except BaseException:
        if spawned is not None:
            _discard(spawned)  # refused before the run took it: killed (told no run, it opened no file)
        raise
    from labd.runs import RunState

    show = not args.json and sys.stderr.isatty()
    result = run_trajectory(config, spec, backend_name, progress=show, spawned=spawned)
    plots: list[str] = []
    if args.plots and result.log_path is not None and result.log_path.exists():
        plots = _write_plots(result.log_path, Path(args.plots))
    summary = dict(result.summary)
    if plots:
        summary["plots"] = plots
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        _print_summary(summary)
    return 0 if result.state is RunState.DONE else 1


def _checked(args: argparse.Namespace) -> tuple[Any, RunSpec, str]:
    """The run the command line asks for, every ConfigError raised before anything starts."""
    from controllers import registry
    from labd.runs import resolve_run

    if args.controller is not None and registry.is_file_spec(args.controller):
        # a local user's own file: loaded here, by the command line only (never named over the network)
        args.controller = registry.load_file(args.controller)
        if args.realtime:
            raise ConfigError(
                "--controller FILE.py:CLASS runs in simulated-clock runs only; install it as a plugin "
                "(entry point labd.controllers) to run it in real time"
            )
    config = config_from_args(args)
    backend_name = args.backend or config.backend
    spec = _spec_from_args(args)
    resolve_run(config, spec)
    if args.plots:
        plots_dir = Path(args.plots)
        try:
            plots_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"--plots {plots_dir}: cannot create the directory: {err}") from err
    return config, spec, backend_name


def _spawn_writer() -> subprocess.Popen[bytes]:
    from logs.writer import spawn_writer

    return spawn_writer()


def _discard(spawned: subprocess.Popen[bytes]) -> None:
    from logs.writer import discard_spawned

    discard_spawned(spawned)


def run_trajectory(
    config: Any,
    spec: RunSpec,
    backend_name: str | None = None,
    *,
    progress: bool = False,
    spawned: subprocess.Popen[bytes] | None = None,
) -> RunResult:
    """One run, as ``labd run trajectory`` makes it: fast runs here, real-time ones in a rig process.

    The log (MCAP) and the summary come back in the result. Study trials (:mod:`labd.studies`) call
    this too, so a trial and the command give the same numbers. ``progress`` allows the bar (stderr).
    ``spawned``: a log writer already booting (logs.writer.spawn_writer), for a fast run's log; this call
    owns it (a real-time run's loop process starts its own: it is discarded).
    """
    from labd.runs import resolve_run

    try:
        name = backend_name or config.backend
        resolved = resolve_run(config, spec)
        fast = _runs_fast(config, name, spec)
        show = progress and _expected_wall_s(resolved.duration_s, fast) > PROGRESS_MIN_S
        if fast:
            writer, spawned = spawned, None  # _run_here's from here on
            return _run_here(config, spec, name, resolved.n_ticks, show, writer)
    finally:
        if spawned is not None:
            _discard(spawned)
    return _run_in_rig_process(config, spec, name, resolved.n_ticks, show)


def _runs_fast(config: Any, backend_name: str, spec: RunSpec) -> bool:
    """Whether this run paces by a simulated clock (then it runs in this process)."""
    if spec.realtime:
        return False
    if spec.realtime is False or config.loop.pacing == "simulated":
        return True  # a backend without a simulated clock refuses this with a clear error
    return config.loop.pacing == "auto" and backend_name == "sim" and config.sim.clock == "simulated"


def _expected_wall_s(duration_s: float, fast: bool) -> float:
    return duration_s / 40.0 if fast else duration_s


def _run_here(
    config: Any,
    spec: RunSpec,
    backend_name: str,
    n_ticks: int,
    progress: bool,
    spawned: subprocess.Popen[bytes] | None = None,
) -> RunResult:
    try:
        with _start_uncollected():
            from hw.registry import backend_class
            from labd.loop import LoopControl
            from labd.loopproc import run_in_process

            control = LoopControl()
            backend_class(backend_name)  # its modules (the simulator's: numba) loaded before the freeze
    except BaseException:
        if spawned is not None:
            _discard(spawned)
        raise
    gc.freeze()  # the start's objects (_start_uncollected): the loop's collection before arming skips them
    # nor during the build (numba's first cached load makes ~100 k more): the loop runs without it anyway
    with _start_uncollected(), _progress(control, n_ticks, progress):
        return run_in_process(config, spec, backend_name, control=control, spawned=spawned)


def _run_in_rig_process(
    config: Any, spec: RunSpec, backend_name: str, n_ticks: int, progress: bool
) -> RunResult:
    from labd.loopproc import LoopProcess

    rig = LoopProcess(config, backend_name)
    rig.start()
    try:
        run_id = rig.submit(spec)
        with _progress(rig._control, n_ticks, progress):
            try:
                return rig.wait(run_id)
            except KeyboardInterrupt:
                rig.stop_run(run_id, wait_s=0)
                return rig.wait(run_id, timeout=10.0)
    finally:
        rig.close()


@contextmanager
def _progress(control: LoopControl, n_ticks: int, enabled: bool) -> Iterator[None]:
    """A rich progress bar fed from the loop's shared tick counter (a thread of its own, 10 Hz)."""
    if not enabled:
        yield
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from labd.loop import Ctl

    stop = threading.Event()
    with Progress(
        TextColumn("[bold]run[/bold]"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} ticks"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    ) as bar:
        task = bar.add_task("run", total=n_ticks)

        def feed() -> None:
            while not stop.wait(0.1):
                bar.update(task, completed=control[Ctl.TICKS])

        t = threading.Thread(target=feed, name="labd-progress", daemon=True)
        t.start()
        try:
            yield
        finally:
            stop.set()
            t.join()


def _write_plots(log_path: Path, out_dir: Path) -> list[str]:
    from logs.plots import write_run_plots

    paths = write_run_plots(log_path, out_dir)
    return [str(p) for p in paths]


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        parts = [f"{f.get('name')}: {f.get('message')}" if isinstance(f, dict) else str(f) for f in v]
        return "; ".join(parts) or "none"
    return str(v)


SUMMARY_ROWS: tuple[tuple[str, str], ...] = (
    ("run_id", "run"),
    ("rig", "rig"),
    ("status", "status"),
    ("stop_reason", "ended by"),
    ("ticks", "ticks"),
    ("ticks_logged", "ticks logged"),
    ("rate_hz", "rate (Hz)"),
    ("duration_s", "duration (s)"),
    ("pacing", "pacing"),
    ("rms_tracking_error_m", "RMS tracking error (m)"),
    ("max_abs_tracking_error_m", "max tracking error (m)"),
    ("rms_tracking_error_rad", "RMS tracking error (rad)"),
    ("max_abs_tracking_error_rad", "max tracking error (rad)"),
    ("xy_max_path_error_m", "max XY path error (m)"),  # the rolling wheel's contact point
    ("xy_rms_path_error_m", "RMS XY path error (m)"),
    ("xy_end_path_error_m", "XY path error at the end (m)"),
    ("psi_end_error_rad", "ψ − ψ_d at the end (rad)"),
    ("theta_end_error_rad", "θ − θ_d at the end (rad)"),
    ("phi_end_error_rad", "φ − φ_d at the end (rad)"),
    ("psi_rms_error_rad", "RMS ψ error (rad)"),
    ("theta_rms_error_rad", "RMS θ error (rad)"),
    ("phi_rms_error_rad", "RMS φ error (rad)"),
    ("max_abs_pendulum_rad", "max |θ| (rad)"),
    ("max_abs_volts", "max |V| applied"),
    ("late_ticks", "late ticks (> ½ period)"),
    ("lateness_p50_us", "lateness p50 (µs)"),
    ("lateness_p99_us", "lateness p99 (µs)"),
    ("lateness_max_us", "lateness max (µs)"),
    ("work_p99_us", "work per tick p99 (µs)"),
    ("supervisor_fallback_share", "share of ticks on the fallback"),
    ("supervisor_switches", "supervisor switches"),
    ("supervisor_first_t_s", "first take-over (s)"),
    ("supervisor_first_reason", "first take-over's reason"),
    ("faults", "faults"),
)


def _print_summary(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="run summary", show_header=False)
    table.add_column("figure", style="bold")
    table.add_column("value")
    shown = {key for key, _ in SUMMARY_ROWS}
    for key, label in SUMMARY_ROWS:
        if key in summary:
            table.add_row(label, _fmt(summary[key]))
        if key == "max_abs_volts":  # the rig's other maxima (named after its fields) follow the cart's
            for other in sorted(k for k in summary if k.startswith("max_abs_") and k not in shown):
                table.add_row(f"max |{other.removeprefix('max_abs_')}|", _fmt(summary[other]))
    Console().print(table)
    # paths on lines of their own, unwrapped, so they can be copied
    if summary.get("log"):
        print(f"log:   {summary['log']}")
    for path in summary.get("plots", []):
        print(f"plot:  {path}")
