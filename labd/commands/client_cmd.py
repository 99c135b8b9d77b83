"""The daemon's CLI client: ``labd runs start|list|show|stop|log``, ``labd estop``, ``labd reset``,
``labd status``. It talks HTTP to ``labd serve``; URL and token come from ``LABD_URL`` / ``LABD_TOKEN``
or from the config (``api.host``, ``api.port``, ``api.token_file``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labd.cli_common import add_config_args, parse_time
from labd.core.errors import ConfigError

if TYPE_CHECKING:
    from rich.console import Console
    from rich.table import Table

    from labd.commands.daemon_client import Client

FINISHED = {"done", "failed", "aborted"}


def client_from_args(args: argparse.Namespace) -> Client:
    """The daemon's client: URL and token from the environment or this command's config."""
    from labd.commands.daemon_client import client_from_args as connect

    return connect(args)


def register(sub: Any) -> None:
    runs = sub.add_parser("runs", help="start, list, inspect and stop runs on the daemon")
    runs_sub = runs.add_subparsers(dest="runs_command", metavar="ACTION", required=True)

    start = runs_sub.add_parser("start", help="start a run (POST /runs)")
    _client_args(start)
    add_request_args(start)
    start.add_argument(
        "--wait", action="store_true", help="follow the run live until it ends, then print its summary"
    )
    start.set_defaults(func=_runs_start)

    watch = runs_sub.add_parser("watch", help="follow the active run live (x, x_d, θ, volts) until it ends")
    _client_args(watch)
    watch.set_defaults(func=_runs_watch)

    lst = runs_sub.add_parser("list", help="list runs from the catalogue, newest first (or --sort)")
    _client_args(lst)
    filters = {
        "rig": "only runs of this rig model",
        "user": "only runs this user started",
        "status": "only runs that ended so (done, failed, aborted) or are running",
        "kind": "only runs of this kind",
        "controller": "only runs of this control law: a built-in kind or a plugin (`labd controllers`)",
        "label": "only runs whose label holds this text",
        "since": "started from: Unix seconds, an ISO time (UTC unless it says), or 2h, 1d ago",
        "until": "started before: the same forms as --since",
        "sort": "started_at (default), ended_at, or a summary metric, e.g. rms_tracking_error_m",
    }
    for key, text in filters.items():
        lst.add_argument(f"--{key}", help=text)
    lst.add_argument("--asc", action="store_true", help="smallest first (default: largest, newest first)")
    lst.add_argument("--limit", type=int, help="runs per page (default: api.max_runs_listed)")
    lst.add_argument("--offset", type=int, default=0, help="skip this many (the previous page's next_offset)")
    lst.add_argument("--after", type=int, help="go on after this run (the previous page's next_after)")
    lst.set_defaults(func=_runs_list)

    reindex = runs_sub.add_parser(
        "reindex", help="rebuild the daemon's run catalogue from its log folder (admin)"
    )
    _client_args(reindex)
    reindex.set_defaults(func=_runs_reindex)

    show = runs_sub.add_parser("show", help="one run in detail")
    _client_args(show)
    show.add_argument("run_id")
    show.set_defaults(func=_runs_show)

    stop = runs_sub.add_parser("stop", help="ramp the active run to 0 V and end it")
    _client_args(stop)
    stop.add_argument("run_id")
    stop.set_defaults(func=_runs_stop)

    log = runs_sub.add_parser("log", help="download a run's MCAP log")
    _client_args(log)
    log.add_argument("run_id")
    log.add_argument("-o", "--output", help="file to write (default: <run_id>.mcap)")
    log.set_defaults(func=_runs_log)

    estop = sub.add_parser("estop", help="emergency stop: 0 V now, latched until `labd reset`")
    _client_args(estop)
    estop.set_defaults(func=_estop)

    reset = sub.add_parser("reset", help="clear latched faults (rig at rest, no run active)")
    _client_args(reset)
    reset.set_defaults(func=_reset)

    status = sub.add_parser("status", help="the daemon's rig, active run and faults")
    _client_args(status)
    status.set_defaults(func=_status)


def add_request_args(parser: argparse.ArgumentParser) -> None:
    """The options that make a run request (POST /runs, POST /queue): see :func:`build_start_body`."""
    parser.add_argument("--kind", default="trajectory", help="run kind (default: %(default)s)")
    parser.add_argument("--duration", type=float, dest="duration_s", help="seconds")
    parser.add_argument("--rate", type=float, dest="rate_hz", help="loop rate, Hz")
    parser.add_argument(
        "--controller", metavar="NAME", help="a built-in or installed plugin's name on the daemon"
    )
    parser.add_argument("--antistiction", action=argparse.BooleanOptionalAction, default=None)
    parser.add_argument(
        "--traj",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="trajectory field, e.g. amplitude_m=0.1",
    )
    parser.add_argument(
        "--override", action="append", default=[], metavar="SECTION.KEY=VALUE", help="run config override"
    )
    parser.add_argument(
        "--points",
        metavar="FILE.csv",
        help="a local trajectory table (columns t_s,x_m), sent as data: trajectory.kind = csv",
    )
    parser.add_argument("--body", help="the whole request body as JSON (other options are merged into it)")
    parser.add_argument("--fast", action="store_true", help="simulated rig only: not paced by the host clock")
    parser.add_argument("--label", help="a label for the run (kept in its log)")


def _client_args(parser: argparse.ArgumentParser) -> None:
    add_config_args(parser)
    parser.add_argument("--json", action="store_true", dest="as_json", help="print the raw JSON answer")


def _console() -> Console:
    from rich.console import Console  # rich, like httpx, only once a command runs

    return Console(width=max(100, Console().width))


def _table(title: str, **kwargs: Any) -> Table:
    from rich.table import Table

    return Table(title=title, **kwargs)


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _key_values(items: list[str], what: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{what} {item!r} is not of the form key=value")
        out[key.strip()] = _parse_value(value.strip())
    return out


def build_start_body(args: argparse.Namespace) -> dict[str, Any]:
    try:
        body: dict[str, Any] = json.loads(args.body) if args.body else {}
    except ValueError as err:
        raise ConfigError(f"--body: not valid JSON ({err})") from None
    if not isinstance(body, dict):
        raise ConfigError("--body must be a JSON object")
    body.setdefault("kind", args.kind)
    for key in ("duration_s", "rate_hz", "controller", "antistiction"):
        value = getattr(args, key)
        if value is not None:
            body[key] = value
    if args.traj:
        body.setdefault("trajectory", {}).update(_key_values(args.traj, "--traj"))
    if args.override:
        body.setdefault("overrides", {}).update(_key_values(args.override, "--override"))
    if getattr(args, "points", None):
        from controllers.config import MAX_TABLE_ROWS
        from labd.api.trajectory_table import parse_table

        try:
            data = Path(args.points).read_bytes()
        except OSError as err:
            raise ConfigError(f"--points: cannot read {args.points}: {err.strerror}") from None
        rows = parse_table(data, f"--points {args.points}", MAX_TABLE_ROWS)
        body.setdefault("trajectory", {}).update({"kind": "csv", "points": rows})
    if args.fast:
        body["realtime"] = False
    if getattr(args, "label", None) is not None:
        body["label"] = args.label
    return body


def _runs_start(args: argparse.Namespace) -> int:
    body = build_start_body(args)
    with client_from_args(args) as client:
        created = client.json("POST", "/runs", json=body)
        if args.as_json and not args.wait:
            print(json.dumps(created, indent=2))
            return 0
        console = _console()
        console.print(f"started run [bold]{created['run_id']}[/bold] ({created['state']})")
        if not args.wait:
            return 0
        if args.as_json:
            run = _wait(client, created["run_id"], console)
        else:
            run = _watch(client, created["run_id"], console)
        if args.as_json:
            print(json.dumps(run, indent=2))
        else:
            _print_run(run, console)
        return 0 if run["state"] == "done" else 1


def _wait(client: Client, run_id: str, console: Console) -> dict[str, Any]:
    with console.status(f"run {run_id} …") as spinner:
        while True:
            run: dict[str, Any] = client.json("GET", f"/runs/{run_id}")
            if run["state"] in FINISHED:
                return run
            spinner.update(f"run {run_id}: {run['state']} ({run['duration_s']:g} s requested)")
            time.sleep(0.2)


def _watch(client: Client, run_id: str | None, console: Console) -> dict[str, Any]:
    """Follow the active run on ``GET /live`` with a progress bar and its live values; its final record."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from labd.commands.daemon_client import DaemonError

    streamed_id: str | None = None
    with client.stream("/live") as response:
        if response.status_code == 200:
            with Progress(
                TextColumn("[bold]{task.fields[run]}"),
                BarColumn(),
                TextColumn("{task.completed:5.1f}/{task.total:g} s"),
                TextColumn("{task.fields[values]}"),
                TimeRemainingColumn(),
                console=console,
                transient=False,
            ) as progress:
                task = None
                event = ""
                for line in response.iter_lines():
                    if line.startswith("event:"):
                        event = line.split(":", 1)[1].strip()
                        continue
                    if not line.startswith("data:"):
                        continue
                    data = json.loads(line.split(":", 1)[1])
                    if event == "run":
                        streamed_id = data["run_id"]
                        if run_id is not None and streamed_id != run_id:
                            break  # another run is active: fall back to polling ours
                        duration = client.json("GET", f"/runs/{streamed_id}")["duration_s"]
                        task = progress.add_task("run", total=duration, run=streamed_id, values="")
                    elif event == "sample" and task is not None:
                        progress.update(task, completed=data["t_s"] or 0.0, values=_live_values(data))
                    elif event == "end":
                        break
    target = run_id or streamed_id
    if target is None:
        raise DaemonError("no run is active")
    return _wait(client, target, console)


def _live_values(d: dict[str, Any]) -> str:
    def mm(v: float | None) -> str:
        return "  –  " if v is None else f"{v * 1e3:+6.1f}"

    theta = d.get("theta_rad")
    volts = d.get("volts_applied")
    return (
        f"x {mm(d.get('x_m'))} mm (x_d {mm(d.get('x_d_m'))})  "
        f"θ {'–' if theta is None else f'{theta:+.4f}'} rad  "
        f"{'–' if volts is None else f'{volts:+5.2f}'} V"
    )


def _runs_watch(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        run = _watch(client, None, _console())
    _print_run(run, _console())
    return 0 if run["state"] == "done" else 1


def _runs_list(args: argparse.Namespace) -> int:
    params: dict[str, Any] = {"offset": args.offset, "order": "asc" if args.asc else "desc"}
    for key in ("rig", "user", "status", "kind", "controller", "label", "sort", "limit", "after"):
        if getattr(args, key) is not None:
            params[key] = getattr(args, key)
    for key in ("since", "until"):
        if getattr(args, key) is not None:
            params[key] = parse_time(getattr(args, key), f"--{key}")
    with client_from_args(args) as client:
        page = client.json("GET", "/runs", params=params)
    runs = page["runs"]
    if page.get("catalogue_error"):
        print(f"labd: {page['catalogue_error']}", file=sys.stderr)
    if args.as_json:
        print(json.dumps(runs, indent=2))
        return 0
    table = _table(f"runs ({len(runs)}, newest first)")
    for col in ("run id", "kind", "state", "started (UTC)", "duration s", "rate Hz", "rms err mm", "log"):
        table.add_column(
            col,
            justify="right" if col.endswith((" s", "Hz", "mm")) else "left",
            no_wrap=col in ("run id", "started (UTC)"),
        )
    for run in runs:
        rms = run["summary"].get("rms_tracking_error_m")
        table.add_row(
            run["run_id"],
            run["kind"],
            _state(run["state"]),
            time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(run["created_at"])),
            f"{run['duration_s']:g}",
            f"{run['rate_hz']:g}",
            "" if rms is None else f"{rms * 1e3:.2f}",
            "yes" if run["log_available"] else "",
        )
    _console().print(table)
    if page.get("next_after") is not None:
        print(f"next page: --after {page['next_after']}")
    return 0


def _runs_reindex(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        answer = client.json("POST", "/runs/reindex", timeout=600.0)
    print(json.dumps(answer) if args.as_json else f"run catalogue rebuilt: {answer['indexed']} runs")
    return 0


def _state(state: str) -> str:
    colour = {"done": "green", "failed": "red", "aborted": "yellow", "running": "cyan"}.get(state)
    return f"[{colour}]{state}[/{colour}]" if colour else state


def _print_run(run: dict[str, Any], console: Console) -> None:
    table = _table(f"run {run['run_id']}", show_header=False)
    table.add_column("field")
    table.add_column("value")
    table.add_row("kind", run["kind"])
    table.add_row("state", _state(run["state"]))
    if run.get("error"):
        table.add_row("error", f"[red]{run['error']}[/red]")
    table.add_row("duration s", f"{run['duration_s']:g}")
    table.add_row("rate Hz", f"{run['rate_hz']:g}")
    table.add_row("log", f"GET /runs/{run['run_id']}/log" if run["log_available"] else "not yet")
    for key, value in run["summary"].items():
        table.add_row(key, _fmt(value))
    console.print(table)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list | dict):
        return json.dumps(value)
    return str(value)


def _runs_show(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        run = client.json("GET", f"/runs/{args.run_id}")
    if args.as_json:
        print(json.dumps(run, indent=2))
    else:
        _print_run(run, _console())
    return 0


def _runs_stop(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        answer = client.json("POST", f"/runs/{args.run_id}/stop")
    print(json.dumps(answer, indent=2) if args.as_json else f"run {answer['run_id']}: {answer['state']}")
    return 0


def _runs_log(args: argparse.Namespace) -> int:
    out = Path(args.output or f"{args.run_id}.mcap")
    with client_from_args(args) as client:
        response = client.request("GET", f"/runs/{args.run_id}/log")
    out.write_bytes(response.content)
    print(f"wrote {out} ({len(response.content)} bytes); inspect it with `labd logs info {out}`")
    return 0


def _estop(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        answer = client.json("POST", "/estop")
    print(json.dumps(answer, indent=2) if args.as_json else answer["message"])
    return 0


def _reset(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        answer = client.json("POST", "/reset")
    if args.as_json:
        print(json.dumps(answer, indent=2))
    else:
        print(answer["message"] + (f": {', '.join(answer['faults'])}" if answer["faults"] else ""))
    return 0 if answer["ok"] else 1


def _status(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        rig = client.json("GET", "/rig")
        health = client.json("GET", "/health")
    if args.as_json:
        print(json.dumps({"rig": rig, "health": health}, indent=2))
        return 0
    table = _table(f"labd at {client.url}", show_header=False)
    table.add_column("field")
    table.add_column("value")
    table.add_row("health", health["status"])
    table.add_row("backend", f"{rig['backend']} ({rig['lifecycle']}{', armed' if rig['armed'] else ''})")
    table.add_row("loop process", f"pid {rig['loop_pid']}" if rig["loop_alive"] else "[red]not running[/red]")
    table.add_row(
        "run", f"{rig['active_run']} ({rig['run_state']})" if rig["active_run"] else rig["run_state"]
    )
    faults = rig["faults"]
    table.add_row("faults", "[red]" + "; ".join(faults) + "[/red]" if faults else "none")
    latest = rig.get("latest")
    if latest:
        table.add_row(
            "latest",
            f"x {latest['x_m'] * 1e3:.1f} mm, θ {latest['theta_rad']:.4f} rad, "
            f"{latest['volts_applied']:.2f} V",
        )
    _console().print(table)
    return 0
