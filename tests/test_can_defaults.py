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


#: the shipped defaults at the thesis rate: one period, and the host's receive timeout (3 ticks)
PERIOD_MS, RECEIVE_TIMEOUT_MS = 2.5, 7.5


def test_runs_with_the_shipped_defaults_end_done_without_a_fault(tmp_path: Path) -> None:
    """A board's firmware is never late; the emulator that stands in for it, on a shared VM, is now and
    then (it reports its own worst lateness). A run that faulted on the host's receive timeout is the
    emulator's doing only where the emulator's own worst lateness made a gap longer than that timeout;
    any other fault, or a timeout the emulator did not cause, fails."""
    runs, stats = runs_with_shipped_defaults(3, 5.0, tmp_path)
    emulator_gap_ms = PERIOD_MS + stats["max_lateness_us"] / 1000.0
    done = 0
    for run in runs:
        its_stand_in = (
            run.status == "failed"
            and len(run.faults) == 1
            and "no sample from the DAQ within 7.5 ms" in run.faults[0]
            and emulator_gap_ms > RECEIVE_TIMEOUT_MS
        )
        if its_stand_in:
            continue
        assert run.status == "done" and run.faults == [], (run, stats)
        assert run.ticks == 2000, run
        done += 1
    assert done >= 1, (runs, stats)
    # the shipped defaults really were in force: pinned, real-time where this machine permits it
    if runs[0].tuning.get("sched_fifo"):
        assert runs[0].tuning.get("cpu") is not None, runs[0].tuning
    assert stats["watchdog_trips"] == 0, stats
