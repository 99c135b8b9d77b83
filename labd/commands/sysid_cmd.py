"""``labd sysid step|friction|fit`` and ``labd params list|show|use``: identification on blocks and the
parameter sets it writes."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labd.cli_common import add_config_args, config_from_args
from labd.core.errors import FitError

if TYPE_CHECKING:
    from labd.config import LabConfig


def register(sub: Any) -> None:
    sysid = sub.add_parser("sysid", help="system identification on blocks (step tests, friction tests, fits)")
    ss = sysid.add_subparsers(dest="sysid_command", metavar="ACTION", required=True)

    step = ss.add_parser(
        "step",
        help="voltage steps on blocks, then both fits and a parameter set",
        description="Run the step series (cart on blocks) through the normal loop as one logged run with "
        "rests at 0 V, then fit A2, A3 and the Coulomb levels (joint position fit) and the thesis's "
        "two-stage fit, write a parameter set and per-step plots.",
    )
    _common_run_args(step)
    step.add_argument(
        "--volts", metavar="V,V,…", type=_volts_list, help="step voltages, DAQ volts (default 1,2,3,4)"
    )
    step.add_argument(
        "--directions",
        choices=("both", "forward", "backward"),
        help="run each step forward, backward or both",
    )
    step.add_argument("--duration-each", metavar="S", type=float, dest="duration_each", help="s per step")
    step.add_argument("--rest", metavar="S", type=float, help="s at 0 V after each step")
    step.add_argument("--repeat", metavar="N", type=int, help="times the series runs")
    step.set_defaults(func=_step)

    fr = ss.add_parser(
        "friction",
        help="slow ramps each way on blocks: breakaway and sliding friction, a set for anti-stiction",
    )
    _common_run_args(fr)
    fr.add_argument(
        "--peak-volts", metavar="V", type=float, dest="peak_volts", help="DAQ volts at each ramp's top"
    )
    fr.add_argument("--ramp-s", metavar="S", type=float, dest="ramp_s", help="s from 0 V to the peak")
    fr.add_argument("--repeat", metavar="N", type=int, help="ramps per direction")
    fr.set_defaults(func=_friction)

    fit = ss.add_parser("fit", help="refit existing step (or friction) logs without moving anything")
    fit.add_argument("logs", nargs="+", metavar="LOG.mcap")
    add_config_args(fit)
    _output_args(fit)
    fit.add_argument("--out", metavar="DIR", help="directory for the plots (default: beside the first log)")
    fit.set_defaults(func=_fit)

    params = sub.add_parser("params", help="parameter sets: list, show, make one current")
    ps = params.add_subparsers(dest="params_command", metavar="ACTION", required=True)
    ls = ps.add_parser("list", help="the parameter sets in params.dir")
    add_config_args(ls)
    ls.add_argument("--json", action="store_true", help="print one JSON array")
    ls.set_defaults(func=_params_list)
    show = ps.add_parser("show", help="print one parameter set")
    show.add_argument("name")
    add_config_args(show)
    show.add_argument("--json", action="store_true", help="print it as JSON")
    show.set_defaults(func=_params_show)
    use = ps.add_parser(
        "use", help="make a set current for the controller (params.rig = 'current'); 'none' clears"
    )
    use.add_argument("name")
    add_config_args(use)
    use.set_defaults(func=_params_use)


def _common_run_args(p: argparse.ArgumentParser) -> None:
    add_config_args(p)
    p.add_argument("--backend", metavar="NAME", help="hardware backend (default: the config's)")
    p.add_argument("--out", metavar="DIR", help="directory for the run log and plots (default: log.dir)")
    p.add_argument(
        "--on-blocks",
        action="store_true",
        dest="on_blocks",
        help="confirm the pendulum is locked and the cart is on its blocks (required on a real rig)",
    )
    _output_args(p)


def _output_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--name", metavar="NAME", help="name of the parameter set (default: <kind>-v<N>)")
    p.add_argument(
        "--no-write", action="store_true", dest="no_write", help="fit only: write no parameter set"
    )
    p.add_argument("--no-plots", action="store_true", dest="no_plots", help="write no PNG plots")


def _volts_list(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of volts") from None


def _config_with_out(args: argparse.Namespace) -> LabConfig:
    from labd.config import load_config

    overrides = list(args.overrides)
    if getattr(args, "out", None):
        overrides.append(f"log.dir={json.dumps(str(args.out))}")
    return load_config(args.config, overrides)


# --- sysid step / friction --------------------------------------------------------------------------


def _step(args: argparse.Namespace) -> int:
    from sysid.design import StepTestDesign

    config = _config_with_out(args)
    design = StepTestDesign.from_config(
        config.sysid.step,
        volts=args.volts,
        duration_each_s=args.duration_each,
        rest_s=args.rest,
        repeat=args.repeat,
        directions=args.directions,
    )
    return _run_and_fit(args, config, design)


def _friction(args: argparse.Namespace) -> int:
    from sysid.design import FrictionTestDesign

    config = _config_with_out(args)
    design = FrictionTestDesign.from_config(
        config.sysid.friction, peak_volts=args.peak_volts, ramp_s=args.ramp_s, repeat=args.repeat
    )
    return _run_and_fit(args, config, design)


def _run_and_fit(args: argparse.Namespace, config: LabConfig, design: Any) -> int:
    from labd.config import validate_logged_config
    from labd.runkinds.sysid import plan_test, run_test
    from sysid.data import STEP_KIND, OnBlocksData
    from sysid.identify import identify_drive, identify_friction

    plan = plan_test(
        config, design, backend=args.backend, on_blocks_confirmed=args.on_blocks
    )  # nothing moved
    _warn_short_steps(config, design)
    result = run_test(config, plan, progress=_progress_printer(plan, design))
    assert result.log_path is not None
    log_path = Path(result.log_path)
    data = OnBlocksData.from_log(log_path, validate_logged_config)
    plots_dir = (
        None if (args.no_plots or not config.sysid.plots) else log_path.with_name(f"{log_path.stem}-plots")
    )
    params_dir = None if args.no_write else Path(config.params.dir)
    identify = identify_drive if plan.kind == STEP_KIND else identify_friction
    try:
        ident = identify([data], params_dir=params_dir, plots_dir=plots_dir, name=args.name)
    except FitError as err:
        raise FitError(
            f"{err} — no parameter set was written; the log {log_path} is kept (refit it with "
            f"`labd sysid fit {log_path}`)"
        ) from err
    summary = {"run_id": result.run_id, "log": str(log_path), **ident.summary}
    _report(args, ident, summary)
    return 0


def _warn_short_steps(config: LabConfig, design: Any) -> None:
    from sysid.design import StepTestDesign

    if isinstance(design, StepTestDesign):
        p = config.rig.plant
        need = 5.0 * p.a2_kg / p.a3_ns_per_m
        if design.duration_each_s < need:
            print(
                f"labd: warning: --duration-each {design.duration_each_s:g} s is shorter than 5·A2/A3 = "
                f"{need:.2f} s (config values): the steps may not reach steady state",
                file=sys.stderr,
            )


def _progress_printer(plan: Any, design: Any) -> Any:
    """A rich progress bar on stderr: time through the run and which step or ramp is running."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    segments = design.segments()
    labels: list[tuple[float, str]] = []
    t = 0.0
    n_moves = sum(1 for _, a, b in segments if a or b)
    k = 0
    for d, a, b in segments:
        if a or b:
            k += 1
            what = f"step {k}/{n_moves}: {a:+.3g} V" if a == b else f"ramp {k}/{n_moves} to {b or a:+.3g} V"
        else:
            what = "rest at 0 V"
        labels.append((t + d, what))
        t += d
    console = Console(stderr=True)
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:.1f} s (run time)"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )
    state: dict[str, Any] = {"task": None}

    def update(t_s: float, total: float, live: dict[str, Any]) -> None:
        if state["task"] is None:
            progress.start()
            state["task"] = progress.add_task(f"{plan.kind} on blocks", total=total)
        label = next((w for end, w in labels if t_s < end), "done")
        volts = live.get("volts_applied")
        desc = f"{plan.kind}: {label}" + (f" (applied {volts:+.2f} V)" if isinstance(volts, float) else "")
        progress.update(state["task"], completed=min(t_s, total), description=desc)
        if t_s >= total:
            progress.stop()

    return update


# --- sysid fit --------------------------------------------------------------------------------------


def _fit(args: argparse.Namespace) -> int:
    from labd.config import validate_logged_config
    from sysid.identify import identify_logs

    config = config_from_args(args)
    first = Path(args.logs[0])
    plots_dir = None
    if not args.no_plots and config.sysid.plots:
        plots_dir = Path(args.out) if args.out else first.with_name(f"{first.stem}-plots")
    params_dir = None if args.no_write else Path(config.params.dir)
    try:
        ident = identify_logs(
            args.logs,
            read_config=validate_logged_config,
            params_dir=params_dir,
            plots_dir=plots_dir,
            name=args.name,
        )
    except FitError as err:
        raise FitError(f"{err} — no parameter set was written") from err
    _report(args, ident, {"logs": [str(p) for p in args.logs], **ident.summary})
    return 0


def _report(args: argparse.Namespace, ident: Any, summary: dict[str, Any]) -> None:
    from rich.console import Console

    from sysid.report import friction_table, per_step_table, print_tables, step_table

    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return
    console = Console()
    set_name = str(ident.parameter_set) if ident.parameter_set else None
    if ident.step_fit is not None:
        print_tables(
            console, step_table(ident.step_fit, parameter_set=set_name), per_step_table(ident.step_fit)
        )
        console.print(
            "thesis method: A3 from each step's steady velocity, A2 by least squares of (5.28), averaged; "
            "it ignores Coulomb friction, which lowers the steady velocity, so its A3 (and A2) come out high."
        )
    elif ident.friction_fit is not None:
        print_tables(console, friction_table(ident.friction_fit, parameter_set=set_name))
    if ident.plots:
        console.print(f"plots: {ident.plots[0].parent}/ ({len(ident.plots)} PNG)")
    if "log" in summary:
        console.print(f"log: {summary['log']}")
    if ident.parameter_set:
        console.print(f"use it: labd params use {ident.parameter_set.stem}")


# --- params -------------------------------------------------------------------------------------------


def _params_list(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from sysid.paramsets import current_set, list_sets

    config = config_from_args(args)
    directory = Path(config.params.dir)
    sets = list_sets(directory)
    current = current_set(directory)
    if args.json:
        print(
            json.dumps(
                [
                    {
                        "name": s.name,
                        "current": s.name == current,
                        "kind": s.kind,
                        "created_utc": s.created_utc,
                        "path": str(s.path),
                        "plant": s.plant,
                        "friction": s.friction,
                    }
                    for s in sets
                ],
                indent=2,
            )
        )
        return 0
    table = Table(title=f"parameter sets in {directory}")
    for col in ("", "name", "kind", "created (UTC)", "A2 kg", "A3 N·s/m", "Fc+ N", "Fc- N", "Fs+ N", "Fs- N"):
        table.add_column(col)

    def f(d: dict[str, Any], k: str) -> str:
        return f"{d[k]:.4g}" if isinstance(d.get(k), (int, float)) else ""

    for s in sets:
        table.add_row(
            "*" if s.name == current else "", s.name, s.kind, s.created_utc,
            f(s.plant, "a2_kg"), f(s.plant, "a3_ns_per_m"),
            f(s.friction, "coulomb_pos_n"), f(s.friction, "coulomb_neg_n"),
            f(s.friction, "static_pos_n"), f(s.friction, "static_neg_n"),
        )  # fmt: skip
    table.caption = (
        f"* current (params.rig = 'current' follows it); this config's controller uses: "
        f"{_applied(config.params.rig_applied, 'its own rig.plant')}, "
        f"simulator: {_applied(config.params.sim_applied, 'its own sim.plant')}"
    )
    Console().print(table)
    return 0


def _applied(name: str, otherwise: str) -> str:
    return name if name and name != "none" else otherwise


def _params_show(args: argparse.Namespace) -> int:
    from sysid.config import read_set, set_path

    config = config_from_args(args)
    directory = Path(config.params.dir)
    data = read_set(directory, args.name)
    if args.json:
        print(json.dumps(data, indent=2, default=str))
    else:
        print(set_path(directory, args.name).read_text(encoding="utf-8"), end="")
    return 0


def _params_use(args: argparse.Namespace) -> int:
    from sysid.paramsets import use_set

    config = config_from_args(args)
    directory = Path(config.params.dir)
    use_set(directory, args.name)
    if args.name.lower() == "none":
        print(
            f"no current parameter set in {directory}: configs with params.rig = 'current' "
            f"use their own values"
        )
        return 0
    print(f"current parameter set in {directory}: {args.name}")
    print("commands started from now use it; a running daemon keeps its set until it is restarted")
    if config.params.rig != "current":
        print(
            f"note: this config sets params.rig = {config.params.rig!r}, so its controller does not follow "
            f"the current set; use --set params.rig=current",
            file=sys.stderr,
        )
    print(
        f"the simulator's true plant stays as configured; point it at the set with "
        f"--set params.sim={args.name}"
    )
    return 0
