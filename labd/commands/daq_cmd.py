"""``labd daq-emulator``: the simulated cart behind a real python-can bus, like the DAQ board."""

from __future__ import annotations

import argparse
from typing import Any

from labd.cli_common import add_config_args, config_from_args


def register(sub: Any) -> None:
    p = sub.add_parser(
        "daq-emulator",
        help="run the DAQ emulator (simulated cart + firmware) on a CAN bus or serial line",
        description=(
            "Stream DAQ_SAMPLE frames from the simulated cart at the configured rate and apply "
            "HOST_COMMAND frames as the board's firmware does (CRC and sequence checks, watchdog). "
            "The host sets rate and watchdog with its configuration frame. With --interface slcan "
            "--channel pty the emulator is the serial adapter and prints the device the host opens. "
            "Prints one JSON line when ready and one with its counters when stopped (Ctrl-C / SIGTERM)."
        ),
    )
    p.add_argument("--interface", help="python-can interface (default: can.interface of the config)")
    p.add_argument(
        "--channel",
        help="channel (default: can.channel); for slcan: 'pty' or a serial port such as /dev/ttyUSB1",
    )
    p.add_argument("--rate", type=float, metavar="HZ", help="tick rate until the host configures one")
    add_config_args(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.interface:
        overrides.append(f"can.interface={_toml_string(args.interface)}")
    if args.channel:
        overrides.append(f"can.channel={_toml_string(args.channel)}")
    if args.rate is not None:
        overrides.append(f"loop.rate_hz={args.rate!r}")
    args.overrides = overrides
    config = config_from_args(args)

    from hw.can.emulator import run_emulator

    run_emulator(config)
    return 0


def _toml_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def main(argv: list[str] | None = None) -> int:
    """``python -m hw.can.emulator …``: this one command without the rest of the CLI's imports."""
    import sys

    from labd.errors import LabError

    parser = argparse.ArgumentParser(prog="labd")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["daq-emulator", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except LabError as err:
        print(f"labd: error: {err}", file=sys.stderr)
        return 2
