"""The DAQ emulator's command line, light enough for every ``labd`` start (argparse only).

``labd daq-emulator`` adds these options to its parser; ``python -m hw.can.firmware`` (:func:`main`) is
the same command without the rest of the CLI's imports.
"""

from __future__ import annotations

import argparse
import sys

from labd.errors import LabError

#: what ``labd daq-emulator --help`` says
DESCRIPTION = (
    "Stream DAQ_SAMPLE frames from the simulated cart at the configured rate and apply "
    "HOST_COMMAND frames as the board's firmware does (CRC and sequence checks, watchdog). "
    "The host sets rate and watchdog with its configuration frame. With --interface slcan "
    "--channel pty the emulator is the serial adapter and prints the device the host opens. "
    "Prints one JSON line when ready and one with its counters when stopped (Ctrl-C / SIGTERM)."
)


def add_emulator_args(parser: argparse.ArgumentParser) -> None:
    """The emulator's own options (``--config`` / ``--set`` are added by whoever builds the parser)."""
    parser.add_argument("--interface", help="python-can interface (default: can.interface of the config)")
    parser.add_argument(
        "--channel",
        help="channel (default: can.channel); for slcan: 'pty' or a serial port such as /dev/ttyUSB1",
    )
    parser.add_argument("--rate", type=float, metavar="HZ", help="tick rate until the host configures one")


def emulator_overrides(args: argparse.Namespace) -> list[str]:
    """``--set`` overrides for the options of :func:`add_emulator_args`, after the user's own."""
    overrides = list(args.overrides)
    if args.interface:
        overrides.append(f"can.interface={_toml_string(args.interface)}")
    if args.channel:
        overrides.append(f"can.channel={_toml_string(args.channel)}")
    if args.rate is not None:
        overrides.append(f"loop.rate_hz={args.rate!r}")
    return overrides


def _toml_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def main(argv: list[str] | None = None) -> int:
    """``python -m hw.can.firmware [--interface I] [--channel C] [--rate HZ] [--config F] [--set k=v]``."""
    parser = argparse.ArgumentParser(prog="python -m hw.can.firmware", description=DESCRIPTION)
    add_emulator_args(parser)
    parser.add_argument("--config", metavar="FILE", help="TOML config (default: configs/lab-cart.toml)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                        help="override one config value (repeatable)")
    args = parser.parse_args(argv)
    from hw.can.firmware import run_emulator  # python-can and the simulator: only when it runs

    # an entry point, like `labd daq-emulator`: it reads the config file and hands the emulator its sections
    from labd.config import backend_setup, load_config

    try:
        run_emulator(backend_setup(load_config(args.config, emulator_overrides(args))))
    except LabError as err:
        print(f"daq-emulator: error: {err}", file=sys.stderr)
        return 2
    return 0
