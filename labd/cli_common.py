"""Pieces every ``labd`` command shares: ``--config`` / ``--set`` and turning errors into messages."""

from __future__ import annotations

import argparse

from labd.config import LabConfig, load_config


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE`` and repeated ``--set section.key=value`` to a command."""
    parser.add_argument("--config", metavar="FILE", help="TOML config (default: configs/lab-cart.toml)")
    parser.add_argument(
        "--set",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        dest="overrides",
        help="override one config value, e.g. --set sim.friction.enabled=false (repeatable)",
    )


def config_from_args(args: argparse.Namespace) -> LabConfig:
    """The validated config named by a command's ``--config`` and ``--set`` arguments."""
    return load_config(args.config, args.overrides)
