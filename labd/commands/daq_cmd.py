"""``labd daq-emulator``: the simulated cart behind a real python-can bus, like the DAQ board."""

from __future__ import annotations

import argparse
from typing import Any

from labd.cli_common import add_config_args, config_from_args


def register(sub: Any) -> None:
    from hw.can.firmware_cli import DESCRIPTION, add_emulator_args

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

    from hw.can.firmware import run_emulator
    from hw.can.firmware_cli import emulator_overrides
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
