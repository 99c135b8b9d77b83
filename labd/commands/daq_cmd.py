"""``labd daq-emulator``: the simulated cart behind a real python-can bus, like the DAQ board."""

from __future__ import annotations

import argparse
from typing import Any

from labd.cli_common import add_config_args, config_from_args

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


def register(sub: Any) -> None:
    p = sub.add_parser(
        "daq-emulator",
        help="run the DAQ emulator (simulated cart + firmware) on a CAN bus or serial line",
        description=DESCRIPTION,
    )
    add_emulator_args(p)
    add_config_args(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import sys

    from hw.can.emulator import run_emulator
    from labd.config import backend_setup
    from labd.loop.pacing import tune_daq_emulator

    args.overrides = emulator_overrides(args)
    config = config_from_args(args)
    loop = config.loop
    tuning = tune_daq_emulator(
        timer_slack_ns=loop.timer_slack_ns, sched_fifo=loop.sched_fifo, loop_priority=loop.sched_priority
    )
    if tuning.sched_fifo:
        print(f"daq-emulator: SCHED_FIFO priority {max(1, loop.sched_priority - 1)}", file=sys.stderr)
    for note in tuning.notes:
        print(f"daq-emulator: {note}", file=sys.stderr)
    run_emulator(backend_setup(config))
    return 0
