"""``labd logs info FILE``, ``labd logs recover FILE [-o OUT]``, ``labd logs compare FILE… [--plots DIR]``."""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.console import Console


def register(sub: Any) -> None:
    logs = sub.add_parser("logs", help="inspect or recover run logs (MCAP)")
    logs_sub = logs.add_subparsers(dest="logs_command", metavar="ACTION", required=True)
    info = logs_sub.add_parser("info", help="channels, message counts, duration and the run summary of a log")
    info.add_argument("file", metavar="FILE", help="a labd run log (.mcap)")
    info.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    info.set_defaults(func=_info)
    rec = logs_sub.add_parser(
        "recover", help="rebuild a log whose writer was killed (keeps every complete chunk)"
    )
    rec.add_argument("file", metavar="FILE", help="the damaged log")
    rec.add_argument("-o", "--out", metavar="OUT", help="the rebuilt log (default: FILE.recovered.mcap)")
    rec.add_argument("--json", action="store_true", help="print one JSON object")
    rec.set_defaults(func=_recover)
    cmp_ = logs_sub.add_parser(
        "compare",
        help="runs of one rig side by side: summary figures, and overlaid error (and X-Y path) plots",
    )
    cmp_.add_argument("files", metavar="FILE", nargs="+", help="two or more labd run logs of one rig")
    cmp_.add_argument("--label", action="append", default=[], help="a name per log, in order (repeat)")
    cmp_.add_argument("--plots", metavar="DIR", help="write compare-*.png into DIR")
    cmp_.add_argument("--json", action="store_true", help="print one JSON object")
    cmp_.set_defaults(func=_compare)


def _info(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from logs.reader import open_log

    log = open_log(args.file, allow_truncated=True)
    ticks = log.ticks()
    events = log.events()
    t = ticks["t_ns"]
    duration_s = float((t[-1] - t[0]) * 1e-9) if len(t) > 1 else 0.0
    counts = {"/tick": len(ticks), "/events": len(events)}
    channels: dict[str, dict[str, Any]] = {
        topic: {
            "encoding": ch.message_encoding,
            "schema": log.scan.schemas[ch.schema_id].name if ch.schema_id in log.scan.schemas else "",
            "messages": counts.get(topic, 0),
        }
        for topic, ch in log.channels.items()
    }
    info = {
        "file": str(log.path),
        "bytes": log.scan.size,
        "labd_version": log.version,
        "run": log.run_metadata,
        "channels": channels,
        "chunks": len(log.scan.chunks),
        "ticks": len(ticks),
        "duration_s": duration_s,
        "events": [{"t_s": e.t_s, "kind": e.kind, "payload": e.payload} for e in events],
        "attachments": [a.name for a in log.scan.attachments],
        "summary": log.summary,
        "complete": log.complete,
        "problem": None if log.complete else log.scan.problem,
    }
    if args.json:
        print(json.dumps(info, default=str))
        return 0
    con = Console()
    if not log.complete:
        con.print(
            f"[yellow]{log.path} is truncated ({log.scan.problem}); shown: its {len(log.scan.chunks)} "
            f"complete chunk(s). `labd logs recover {log.path}` rebuilds a complete file.[/yellow]"
        )
    head = Table(title=f"{log.path.name}", show_header=False)
    head.add_column("key", style="bold")
    head.add_column("value")
    head.add_row("labd version", log.version)
    for key in ("run_id", "kind", "backend", "controller", "rate_hz", "duration_s"):
        if key in log.run_metadata:
            head.add_row(key, log.run_metadata[key].strip('"'))
    head.add_row("ticks", f"{len(ticks)}")
    head.add_row("logged span", f"{duration_s:.3f} s")
    head.add_row("file", f"{log.scan.size / 1e6:.2f} MB in {len(log.scan.chunks)} zstd chunks")
    head.add_row("attachments", ", ".join(a.name for a in log.scan.attachments) or "-")
    con.print(head)
    chans = Table(title="channels")
    for col in ("topic", "encoding", "schema", "messages"):
        chans.add_column(col, justify="right" if col == "messages" else "left")
    for topic, c in channels.items():
        chans.add_row(topic, c["encoding"], c["schema"], str(c["messages"]))
    con.print(chans)
    if events:
        ev = Table(title="events")
        ev.add_column("t [s]", justify="right")
        ev.add_column("kind")
        ev.add_column("payload", overflow="fold")
        for e in events[:50]:
            ev.add_row(f"{e.t_s:.4f}", e.kind, json.dumps(e.payload, default=str)[:200])
        if len(events) > 50:
            ev.add_row("…", f"{len(events) - 50} more", "")
        con.print(ev)
    _print_summary(con, log)
    return 0


def _print_summary(con: Console, log: Any) -> None:
    from rich.table import Table

    from labd.replay import run_summary_rows

    rows = run_summary_rows(log)
    if not rows:
        con.print("[yellow]no run summary: the run never finished (recovered or aborted log)[/yellow]")
        return
    table = Table(title="run summary", show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value", overflow="fold")
    for k, v in rows:
        table.add_row(k, v)
    con.print(table)


def _recover(args: argparse.Namespace) -> int:
    from logs.recover import recover_log

    res = recover_log(args.file, args.out)
    if args.json:
        print(
            json.dumps(
                {
                    "source": str(res.source),
                    "out": str(res.out),
                    "ticks": res.ticks,
                    "events": res.events,
                    "chunks_kept": res.chunks_kept,
                    "chunks_dropped": res.chunks_dropped,
                    "bytes_dropped": res.bytes_dropped,
                    "was_complete": res.was_complete,
                    "problem": res.problem,
                    "duration_s": res.duration_s,
                }
            )
        )
        return 0
    if res.was_complete:
        print(f"{res.source} was complete; rewrote it.")
    else:
        print(f"{res.source}: {res.problem}")
    dropped = f", {res.chunks_dropped} damaged chunk(s) dropped" if res.chunks_dropped else ""
    print(
        f"recovered {res.ticks} ticks ({res.duration_s:.3f} s) and {res.events} events from "
        f"{res.chunks_kept} complete chunk(s){dropped}; {res.bytes_dropped} trailing bytes dropped"
    )
    print(f"wrote {res.out}")
    return 0


#: the summary figures ``labd logs compare`` puts side by side, where the logs have them
COMPARE_KEYS = (
    "status",
    "controller",
    "rms_tracking_error_m",
    "max_abs_tracking_error_m",
    "rms_tracking_error_rad",
    "max_abs_tracking_error_rad",
    "xy_max_path_error_m",
    "xy_rms_path_error_m",
    "xy_end_path_error_m",
    "orientation_end_error_rad",
    "psi_end_error_rad",
    "theta_end_error_rad",
    "phi_end_error_rad",
)


def _compare(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from labd.core.errors import ConfigError
    from logs.plots import write_compare_plots
    from logs.reader import open_log

    if len(args.files) < 2:
        raise ConfigError(f"logs compare: needs two or more logs, got {len(args.files)}")
    if args.label and len(args.label) != len(args.files):
        raise ConfigError(f"logs compare: --label given {len(args.label)} times for {len(args.files)} logs")
    logs = [open_log(f) for f in args.files]
    rigs = {log.rig for log in logs}
    if len(rigs) > 1:
        raise ConfigError(f"compare: the logs are of different rigs ({', '.join(sorted(rigs))})")
    labels = args.label or [log.path.stem for log in logs]
    rows: dict[str, dict[str, Any]] = {}
    for label, log in zip(labels, logs, strict=True):
        s = dict(log.summary)
        s.setdefault("controller", log.run_metadata.get("controller", "").strip('"'))
        rows[label] = {k: s[k] for k in COMPARE_KEYS if k in s}
    plots = [str(p) for p in write_compare_plots(logs, args.plots, labels)] if args.plots else []
    if args.json:
        print(json.dumps({"runs": rows, "plots": plots}, default=str))
        return 0
    table = Table(title="runs compared")
    table.add_column("figure", style="bold")
    for label in labels:
        table.add_column(label)
    for key in COMPARE_KEYS:
        if any(key in r for r in rows.values()):
            table.add_row(key, *(_cell(rows[label].get(key)) for label in labels))
    Console().print(table)
    for p in plots:
        print(f"plot:  {p}")
    return 0


def _cell(v: Any) -> str:
    if v is None:
        return "–"
    return f"{v:.4g}" if isinstance(v, float) else str(v)
