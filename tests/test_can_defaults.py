"""CAN runs with the shipped real-time settings (the loop pinned under SCHED_FIFO where permitted, the
DAQ's 3-tick watchdog, the 3-tick receive timeout: nothing widened) against ``labd daq-emulator`` over
udp_multicast: each ends done, every tick run, the watchdog never tripped. How late the ticks were is a
figure of the machine as much as of labd (on a shared VM 0.3–2 % of them, with the same code), so it is
measured where such figures are, beside the machine's floor: ``python -m bench can`` makes the same
runs, 20 of 15 s, and reports their worst late share."""

from __future__ import annotations

from pathlib import Path

import pytest

from hw.can.harness import runs_with_shipped_defaults

pytestmark = pytest.mark.realtime  # paced by the DAQ's clock: runs in make test's serial phase


def test_runs_with_the_shipped_defaults_end_done_without_a_fault(tmp_path: Path) -> None:
    runs, stats = runs_with_shipped_defaults(3, 5.0, tmp_path)
    for run in runs:
        assert run.status == "done" and run.faults == [], run
        assert run.ticks == 2000, run
    # the shipped defaults really were in force: pinned, real-time where this machine permits it
    if runs[0].tuning.get("sched_fifo"):
        assert runs[0].tuning.get("cpu") is not None, runs[0].tuning
    assert stats["watchdog_trips"] == 0, stats
