"""How an isolated plugin's process waits for the loop's requests (spinning around each one's due time,
woken through the pipe otherwise) and follows the loop's scheduling: whenever a request comes, on time,
early, late or after a long pause, the answer is the one the same law gives in this process; the
warm-up before arming never touches the run's instance; and beside a pinned SCHED_FIFO loop the plugin's
process runs on another CPU, two priorities below (the DAQ emulator's is the one between)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from controllers import registry
from controllers.isolation import IsolatedLaw
from controllers.pipeline import ControlPipeline
from controllers.plugin import ControllerPlugin
from labd.assembly import build_pipeline
from labd.config import load_config

#: a law with state, so that a call the run's instance should not have made shows in its answers
COUNTING_LAW = """
from controllers.plugin import ControllerPlugin


class Counting(ControllerPlugin):
    name = "counting"

    def __init__(self, rig, params):
        super().__init__(rig, params)
        self.calls = 0
        self.total = 0.0

    def command(self, t_s, q, dq, desired):
        self.calls += 1
        e = q[0] - desired[0][0]
        self.total += e
        return [-(8.0 * e - 90.0 * q[1] + 0.5 * dq[1]) + 0.01 * self.total + 1e-3 * self.calls]
"""


@pytest.fixture()
def counting(tmp_path: Path) -> str:
    path = tmp_path / "counting.py"
    path.write_text(COUNTING_LAW)
    return registry.load_file(f"{path}:Counting")


@pytest.fixture()
def pipeline(counting: str, tmp_path: Path) -> Iterator[ControlPipeline]:
    cfg = load_config(
        overrides=[f"log.dir='{tmp_path}'", f"controller.kind='{counting}'", "loop.rate_hz=1000.0"]
    )
    pipe = build_pipeline(cfg)
    pipe.start()
    try:
        yield pipe
    finally:
        pipe.close()


def _in_process(kind: str, iso: IsolatedLaw) -> ControllerPlugin:
    cls = registry.plugin_class(kind)
    return cls(iso.rig, None)


def test_an_isolated_plugin_answers_what_it_answers_in_process_whenever_the_request_comes(
    pipeline: ControlPipeline, counting: str
) -> None:
    iso = pipeline.supervisor.candidate
    assert isinstance(iso, IsolatedLaw) and iso.spin_ns > 0
    pipeline.reset()
    pipeline.follow_loop()  # warms a spare instance: the run's is untouched
    iso.simulated_clock()  # a generous deadline: this is about the answers, not their speed
    oracle = _in_process(counting, iso)
    period = iso.rig.period_s
    # back to back (before the spin window), one period apart (inside it), three periods apart (past
    # it: woken through the pipe), and after a pause longer than the process's idle check
    gaps = [0.0] * 5 + [period] * 20 + [3 * period] * 5 + [0.0, 0.6, period, period, 0.0]
    for k, gap in enumerate(gaps):
        time.sleep(gap)
        q, dq = [0.01 * k, -0.02 * k], [0.1, 0.05 * k]
        desired = ([0.005 * k], [0.0], [0.0])
        iso.set_time(k * period)
        got = iso.update(q, dq, desired, period, [])
        want = [float(v) for v in oracle.command(k * period, q, dq, desired)]
        assert got == want, (k, gap)
    assert len(iso.round_trips_ns) == len(gaps)


def test_beside_a_pinned_sched_fifo_loop_the_plugin_runs_on_another_cpu_below_the_daq_emulator(
    pipeline: ControlPipeline,
) -> None:
    cpus = os.sched_getaffinity(0)
    if len(cpus) < 2:
        pytest.skip("one CPU: nowhere else to put the plugin's process")
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    try:
        os.sched_setaffinity(0, {max(cpus)})
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        except OSError:
            pytest.skip("SCHED_FIFO not permitted here")
        pipeline.reset()
        pipeline.follow_loop()
        pid = pipeline.supervisor.candidate._proc.pid
        assert os.sched_getscheduler(pid) == os.SCHED_FIFO
        # the DAQ emulator runs at the loop's priority less one (tune_daq_emulator): the plugin below it
        assert os.sched_getparam(pid).sched_priority == 48
        assert max(cpus) not in os.sched_getaffinity(pid)
    finally:
        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
        os.sched_setaffinity(0, cpus)
