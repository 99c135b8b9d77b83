"""``labd queue add|list|rm|move|pause|resume``: the daemon's run queue (``/queue``, operator)."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from labd.commands.client_cmd import (
    _client_args,
    _console,
    _table,
    add_request_args,
    build_start_body,
    client_from_args,
)


def register(sub: Any) -> None:
    queue = sub.add_parser("queue", help="the daemon's run queue: runs start in turn as the rig is ready")
    queue_sub = queue.add_subparsers(dest="queue_command", metavar="ACTION", required=True)

    add = queue_sub.add_parser("add", help="queue a run (the options of `labd runs start`)")
    _client_args(add)
    add_request_args(add)
    add.set_defaults(func=_add)

    lst = queue_sub.add_parser("list", help="paused or not, the running item, the pending ones in order")
    _client_args(lst)
    lst.set_defaults(func=_list)

    rm = queue_sub.add_parser("rm", help="remove a pending item")
    _client_args(rm)
    rm.add_argument("item_id", type=int)
    rm.set_defaults(func=_rm)

    move = queue_sub.add_parser("move", help="move a pending item to INDEX (0 = next to run)")
    _client_args(move)
    move.add_argument("item_id", type=int)
    move.add_argument("index", type=int)
    move.set_defaults(func=_move)

    for name, text in (
        ("pause", "nothing new starts (a running run goes on)"),
        ("resume", "go on with the next pending item (refused while a fault is latched)"),
    ):
        action = queue_sub.add_parser(name, help=text)
        _client_args(action)
        action.set_defaults(func=_pause if name == "pause" else _resume)


def _add(args: argparse.Namespace) -> int:
    body = build_start_body(args)
    with client_from_args(args) as client:
        item = client.json("POST", "/queue", json=body)
    print(json.dumps(item, indent=2) if args.as_json else f"queued item {item['id']} ({body['kind']})")
    return 0


def _rm(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        item = client.json("DELETE", f"/queue/{args.item_id}")
    print(json.dumps(item, indent=2) if args.as_json else f"removed item {item['id']}")
    return 0


def _move(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        items = client.json("POST", f"/queue/{args.item_id}/move", json={"index": args.index})
    order = "pending: " + " ".join(str(i["id"]) for i in items)
    print(json.dumps(items, indent=2) if args.as_json else order)
    return 0


def _pause(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        _print(client.json("POST", "/queue/pause"), args.as_json)
    return 0


def _resume(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        _print(client.json("POST", "/queue/resume"), args.as_json)
    return 0


def _list(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        _print(client.json("GET", "/queue"), args.as_json)
    return 0


def _print(queue: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(queue, indent=2))
        return
    console = _console()
    state = f"[yellow]paused[/yellow]: {queue['reason']}" if queue["paused"] else "[green]running[/green]"
    console.print(f"queue {state}")
    items = ([queue["running"]] if queue["running"] else []) + queue["pending"] + queue["history"][:5]
    table = _table("")
    for col in ("id", "state", "kind", "label", "queued by", "queued (UTC)", "run id", "error"):
        table.add_column(col, no_wrap=col not in ("label", "error"))
    for i in items:
        request = i["request"]
        table.add_row(
            str(i["id"]), i["state"], str(request.get("kind", "")), str(request.get("label", "")),
            i["queued_by"], time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(i["queued_at"])),
            i["run_id"] or "", i["error"] or "",
        )  # fmt: skip
    console.print(table)
