"""``labd config show|check`` and ``labd backends``."""

from __future__ import annotations

import argparse
import json
from typing import Any

from labd.cli_common import add_config_args, check_controllers, config_from_args


def register(sub: Any) -> None:
    cfg = sub.add_parser("config", help="show or check a configuration")
    cfg_sub = cfg.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = cfg_sub.add_parser("show", help="print the resolved configuration as JSON")
    add_config_args(show)
    show.set_defaults(func=_show)
    check = cfg_sub.add_parser("check", help="validate a configuration and say so")
    add_config_args(check)
    check.set_defaults(func=_check)
    backends = sub.add_parser("backends", help="list the hardware backends labd can open")
    backends.set_defaults(func=_backends)


def _show(args: argparse.Namespace) -> int:
    print(json.dumps(config_from_args(args).to_toml_dict(), indent=2, ensure_ascii=False))
    return 0


def _check(args: argparse.Namespace) -> int:
    """Everything ``labd run trajectory`` checks before its first tick: the config, the run resolved
    from it, the backend by name, the controllers, and a backend that is no hardware (the simulator)
    built and configured at the run's period. A hardware backend is named, not opened."""
    from hw.registry import backend_class
    from labd.config import backend_setup
    from labd.loop.runloop import preflight
    from labd.runs import RunSpec, resolve_run

    cfg = config_from_args(args)
    run = resolve_run(cfg, RunSpec(kind="trajectory"))
    cls = backend_class(cfg.backend)
    check_controllers(run.config)
    if cls.hardware:
        built = f"backend {cfg.backend!r} is hardware: found, not opened"
    else:
        backend = cls.from_setup(backend_setup(run.config))
        try:
            preflight(run, backend)
        finally:
            backend.close()
        built = f"backend {cfg.backend!r} built and configured at {run.rate_hz:g} Hz"
    print(f"config {cfg.name!r} is valid ({built}; the controllers build from it)")
    return 0


def _backends(args: argparse.Namespace) -> int:
    from hw.registry import available_backends

    for name in available_backends():
        print(name)
    return 0
