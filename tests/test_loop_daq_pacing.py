"""DAQ-paced lateness: a gap in the DAQ's samples shows as the ticks it cost, not as a permanent offset."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from hw.base import Backend, Clock, Sample, StatusFlags
from labd.config import load_config
from labd.loop import LoopControl, execute_run
from labd.loopproc import ActiveRun, close_run_log, open_run_log
from labd.runs import RunSpec, RunState, resolve_run
from logs.reader import open_log

RATE_HZ = 400.0


class StallingDaq(Backend):
    """A DAQ board on its own crystal: one sample per period, consecutive sequence numbers and sample
    times — and once, a stall of ``stall_periods`` after which its whole grid is that much later."""

    name = "stalling-daq"

    def __init__(self, *, period_s: float, stall_at: int, stall_periods: int) -> None:
        super().__init__(period_s=period_s)
        self.stall_at, self.stall_periods = stall_at, stall_periods
        self._k = 0
        self._next = 0.0

    @property
    def clock(self) -> Clock:
        return Clock.DAQ

    def _configure(self, period_s: float, on_blocks: bool) -> None:
        self._k = 0
        self._next = 0.0

    def _read(self) -> Sample:
        period = self.period_s
        if self._next == 0.0:
            self._next = time.perf_counter() + period
        if self._k == self.stall_at:
            self._next += self.stall_periods * period  # the board hiccups; its grid moves for good
        while time.perf_counter() < self._next:
            pass
        self._next += period
        k = self._k
        self._k += 1
        return Sample(round(k * period * 1e9), k, (0, 0), StatusFlags.ARMED)

    def _write(self, command: Sequence[float]) -> None:
        pass

    def _close(self) -> None:
        pass


@pytest.mark.realtime
def test_a_daq_stall_costs_its_ticks_once_and_the_lateness_floor_follows_the_grid(tmp_path: Path) -> None:
    cfg = load_config(overrides=["sim.friction.enabled=false", 'loop.pacing="daq"'])
    run = resolve_run(cfg, RunSpec(duration_s=3.0, rate_hz=RATE_HZ, realtime=True, out=tmp_path / "daq.mcap"))
    bk = StallingDaq(period_s=1 / run.config.loop.rate_hz, stall_at=400, stall_periods=3)
    ring, writer = open_run_log(run, backend_name=bk.name)
    try:
        outcome = execute_run(run, bk, ring, LoopControl())
    finally:
        bk.close()
    close_run_log(ActiveRun(run, ring, writer), dict(outcome.summary), outcome.state)
    assert outcome.state is RunState.DONE
    s = outcome.summary
    assert s["daq_gap_ticks"] >= 3  # the stall, counted in ticks (a loaded VM may add a hiccup of its own)
    log = open_log(tmp_path / "daq.mcap")
    gaps = [e for e in log.events() if e.kind == "daq_gap"]
    assert len(gaps) == 1 and gaps[0].payload["shift_us"] == pytest.approx(3 * 1e6 / RATE_HZ, rel=0.2)
    late = log.ticks()["lateness_ns"] > 0.5e9 / RATE_HZ
    # before the floor followed the grid, every tick after the stall counted late; now the stall costs a
    # few ticks and the rest are on time, but for what the VM's own stalls cost the fake board
    assert late[410:].mean() < 0.3, int(late[410:].sum())
    assert gaps[0].t_s == pytest.approx(400 / RATE_HZ, abs=0.05)
