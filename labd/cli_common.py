"""Pieces every ``labd`` command shares: ``--config`` / ``--set``, times given on the command line, and
turning errors into messages.

Light at import (standard library only): every command's parser is built on each ``labd`` start, so the
config models (pydantic, numpy, the controllers' sections) are imported when a command reads its config.
"""

from __future__ import annotations

import argparse
import re
import time
from datetime import UTC, datetime
from typing import TYPE_CHECKING

from labd.core.errors import ConfigError

if TYPE_CHECKING:
    from labd.config import LabConfig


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
    from labd.config import load_config

    return load_config(args.config, args.overrides)


def check_controllers(config: LabConfig) -> None:
    """Build the control pipeline (law, observer, trajectory within limits) as a run would, so that a
    config whose numbers are each in range but together unusable fails here with a one-line message."""
    from labd.assembly import build_pipeline

    try:
        build_pipeline(config)
    except ConfigError:
        raise
    except (ValueError, ArithmeticError) as err:  # numpy's LinAlgError is a ValueError
        raise ConfigError(f"controller: {' '.join(str(err).split())}") from err


_AGO = re.compile(r"(\d+(?:\.\d+)?)([smhd])")
_UNIT_S = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}


def parse_time(text: str, what: str, *, now: float | None = None) -> float:
    """Unix seconds from ``1766000000``, ``2026-12-18T09:30`` (UTC unless it says) or ``2h`` (ago)."""
    value = text.strip()
    ago = _AGO.fullmatch(value)
    if ago:
        return (time.time() if now is None else now) - float(ago.group(1)) * _UNIT_S[ago.group(2)]
    try:
        return float(value)
    except ValueError:
        pass
    try:
        parsed = datetime.fromisoformat(value)
    except ValueError:
        raise ConfigError(
            f"{what}: {text!r} is not a time (Unix seconds, an ISO time like 2026-12-18T09:30, or 30m/2h/1d)"
        ) from None
    return (parsed if parsed.tzinfo else parsed.replace(tzinfo=UTC)).timestamp()
