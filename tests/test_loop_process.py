"""The rig's own process: real-time runs, e-stop, stop, SIGTERM and kill -9 of the loop process."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Iterator
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from labd.config import load_config
from labd.core.errors import ConfigError, LifecycleError
from labd.loopproc import LoopBusyError, LoopProcess
from labd.loopproc.handle import describe_exit
from labd.runs import RunSpec, RunState
from labd.safety import FaultCode
from logs.reader import open_log

pytestmark = pytest.mark.realtime  # paced by the host clock: runs in make test's serial phase


@pytest.fixture(scope="module")
def rig() -> Iterator[LoopProcess]:
    r = LoopProcess(load_config()).start()
    try:
        yield r
    finally:
        r.close()


def _wait_ticks(rig: LoopProcess, n: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while rig.live()["ticks"] < n:
        assert time.monotonic() < deadline, "the run did not reach the tick count in time"
        time.sleep(0.01)


def test_realtime_5s_at_1khz_has_no_fault(rig: LoopProcess, tmp_path: Path) -> None:
    run_id = rig.submit(RunSpec(duration_s=5.0, rate_hz=1000.0, realtime=True, out=tmp_path / "rt.mcap"))
    _wait_ticks(rig, 500)
    st = rig.status()
    assert st.run_id == run_id and st.run_state is RunState.RUNNING and st.armed
    assert st.sample is not None and abs(st.sample["x_m"]) < 0.45
    result = rig.wait(run_id, timeout=30)
    s = result.summary
    assert result.state is RunState.DONE and s["faults"] == []
    assert s["ticks"] == s["ticks_logged"] == 5000 and s["pacing"] == "host"
    ticks = open_log(result.log_path).ticks()
    assert len(ticks) == 5000
    # paced by the host clock: 5000 ticks of 1 ms of simulated time
    assert ticks["t_ns"][-1] == 4999 * 1_000_000
    assert s["lateness_p50_us"] is not None and s["lateness_p50_us"] < 500
    assert not rig.status().armed


def test_estop_latches_until_reset(rig: LoopProcess, tmp_path: Path) -> None:
    run_id = rig.submit(RunSpec(duration_s=5.0, rate_hz=400.0, realtime=True, out=tmp_path / "e.mcap"))
    _wait_ticks(rig, 100)
    latency = rig.estop(wait_s=2.0)
    assert latency is not None and latency < 0.0025 + 0.05  # within a period (+ scheduling on a busy box)
    result = rig.wait(run_id, timeout=10)
    assert result.state is RunState.ABORTED
    assert [f["name"] for f in result.summary["faults"]] == ["estop"]
    ticks = open_log(result.log_path).ticks()
    assert ticks["fault"][-1] == FaultCode.ESTOP and ticks["volts_applied"][-1] == 0.0
    assert np.all(ticks["fault"][:-1] == 0)
    assert [f["name"] for f in rig.status().faults] == ["estop"]
    with pytest.raises(LoopBusyError, match="fault is latched"):
        rig.submit(RunSpec(duration_s=1.0))
    rig.reset()
    assert rig.status().faults == []
    run_id = rig.submit(RunSpec(duration_s=0.5, realtime=False, out=tmp_path / "after.mcap"))
    assert rig.wait(run_id, timeout=10).state is RunState.DONE


def test_busy_while_a_run_is_active_and_stop_ramps_to_zero(rig: LoopProcess, tmp_path: Path) -> None:
    run_id = rig.submit(RunSpec(duration_s=10.0, rate_hz=400.0, realtime=True, out=tmp_path / "s.mcap"))
    with pytest.raises(LoopBusyError, match="is active"):
        rig.submit(RunSpec(duration_s=1.0))
    with pytest.raises(LoopBusyError):
        rig.reset()
    _wait_ticks(rig, 200)
    result = rig.stop_run(run_id, wait_s=10)
    assert result is not None and result.state is RunState.ABORTED
    assert result.summary["stop_reason"] == "stop requested" and result.summary["faults"] == []
    ticks = open_log(result.log_path).ticks()
    assert len(ticks) == result.summary["ticks"] == result.summary["ticks_logged"]
    v = np.abs(ticks["volts_applied"])
    ramp = v[-80:]  # safety.stop_ramp_s = 0.2 s at 400 Hz
    envelope = v[-81] * (np.arange(79, -1, -1) / 80)
    assert np.all(ramp <= envelope + 1e-12) and ramp[-1] == 0.0


def test_bad_requests_are_refused_with_nothing_moving(rig: LoopProcess, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="duration_s"):
        rig.submit(RunSpec(duration_s=-1.0))
    # a plant integrated at a 20 ns step costs ~2500 steps per 20 kHz tick: far more than 50 µs
    slow_plant = RunSpec(
        duration_s=1.0,
        rate_hz=20000.0,
        realtime=True,
        out=tmp_path / "no.mcap",
        overrides=["sim.internal_step_s=2e-8"],
    )
    with pytest.raises(ConfigError, match=r"impossible here: the period \(50 µs\) is shorter than the"):
        rig.submit(slow_plant, timeout=30)
    assert not (tmp_path / "no.mcap").exists()
    st = rig.status()
    assert st.run_id is None and not st.armed and st.faults == []


def test_reset_after_a_travel_fault(rig: LoopProcess, tmp_path: Path) -> None:
    from labd.runs import VoltageProfile

    push = RunSpec(
        kind="friction_ramp",
        profile=VoltageProfile(((3.0, 4.0, 4.0),)),
        realtime=False,
        overrides=["safety.travel_limit_m=0.1"],
        out=tmp_path / "push.mcap",
    )
    result = rig.wait(rig.submit(push), timeout=20)
    assert result.state is RunState.FAILED and result.summary["faults"][0]["name"] == "travel_limit"
    assert [f["name"] for f in rig.status().faults] == ["travel_limit"]
    with pytest.raises(LoopBusyError, match="travel_limit"):
        rig.submit(RunSpec(duration_s=1.0))
    rig.reset()  # the cart coasts to rest under friction (simulated time passes while it is checked)
    assert rig.status().faults == []
    done = rig.wait(rig.submit(RunSpec(duration_s=0.5, realtime=False, out=tmp_path / "ok.mcap")), 20)
    assert done.state is RunState.DONE


def test_sigterm_mid_run_leaves_zero_volts(tmp_path: Path) -> None:
    with LoopProcess(load_config()) as rig:
        run_id = rig.submit(RunSpec(duration_s=10.0, rate_hz=400.0, realtime=True, out=tmp_path / "t.mcap"))
        _wait_ticks(rig, 200)
        assert rig.pid is not None
        os.kill(rig.pid, signal.SIGTERM)
        result = rig.wait(run_id, timeout=10)
        assert result.state is RunState.ABORTED and result.summary["stop_reason"] == "signal SIGTERM"
        ticks = open_log(result.log_path).ticks()
        assert ticks["volts_applied"][-1] == 0.0 and np.any(ticks["volts_applied"][:-1] != 0.0)
        assert len(ticks) == result.summary["ticks_logged"]
        deadline = time.monotonic() + 5
        while rig.alive and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not rig.alive  # the loop process exits after a SIGTERM, having left 0 V
        with pytest.raises(LifecycleError):
            rig.submit(RunSpec(duration_s=1.0))


def test_kill_9_of_the_loop_process_leaves_a_readable_log(tmp_path: Path) -> None:
    deaths: list[float] = []
    rig = LoopProcess(load_config(), on_death=lambda r: deaths.append(time.monotonic()))
    rig.start()
    try:
        run_id = rig.submit(RunSpec(duration_s=10.0, rate_hz=1000.0, realtime=True, out=tmp_path / "k.mcap"))
        _wait_ticks(rig, 1000)
        assert rig.pid is not None
        ticks_before = rig.live()["ticks"]
        t_kill = time.monotonic()
        os.kill(rig.pid, signal.SIGKILL)
        result = rig.wait(run_id, timeout=20)
        assert rig.death_detected_at is not None and rig.death_detected_at - t_kill < 0.1
        assert deaths and not rig.alive
        assert result.state is RunState.FAILED
        assert result.summary["faults"][0]["name"] == "loop_died"
        assert "killed by SIGKILL" in result.summary["stop_reason"]  # not "exit code None"
        assert [f["name"] for f in rig.status().faults] == ["loop_died"]
        log = open_log(result.log_path)
        ticks = log.ticks()
        # all but at most the last 0.2 s (200 ticks at 1 kHz) of what the loop had done
        assert len(ticks) >= ticks_before - 200
        assert len(ticks) == result.summary["ticks_logged"]
        np.testing.assert_array_equal(ticks["seq"], np.arange(len(ticks)))
        assert log.summary["status"] == "failed"
        assert log.summary["faults"][0]["name"] == "loop_died"
    finally:
        rig.close()


OWNER_SCRIPT = """
import sys, time
from pathlib import Path
from labd.config import load_config
from labd.loopproc import LoopProcess
from labd.runs import RunSpec

if __name__ == "__main__":
    rig = LoopProcess(load_config()).start()
    rig.submit(RunSpec(duration_s=30.0, rate_hz=400.0, realtime=True, out=Path(sys.argv[1])))
    print(rig.pid, flush=True)
    time.sleep(60)
"""


def test_loop_stops_when_its_owner_is_killed(tmp_path: Path) -> None:
    import subprocess
    import sys

    script = tmp_path / "owner.py"
    script.write_text(OWNER_SCRIPT)
    log_path = tmp_path / "o.mcap"
    owner = subprocess.Popen([sys.executable, str(script), str(log_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert owner.stdout is not None
        loop_pid = int(owner.stdout.readline())
        time.sleep(0.5)
        owner.kill()
        owner.wait(10)
        deadline = time.monotonic() + 5
        while _pid_alive(loop_pid):
            assert time.monotonic() < deadline, "the loop process kept running without its owner"
            time.sleep(0.02)
    finally:
        if owner.poll() is None:
            owner.kill()
            owner.wait(10)
        if owner.stdout is not None:
            owner.stdout.close()
    # the writer finished the log by itself when its owner died: readable, every tick in sequence
    deadline = time.monotonic() + 10
    while True:
        try:
            ticks = open_log(log_path).ticks()
            break
        except Exception:
            assert time.monotonic() < deadline
            time.sleep(0.1)
    assert len(ticks) > 100
    np.testing.assert_array_equal(ticks["seq"], np.arange(len(ticks)))
    # the loop's own verdict reached the file: the tick that saw the owner gone wrote 0 V, and the
    # summary the writer finished alone names the fault
    assert ticks["fault"][-1] == FaultCode.OWNER_DIED and ticks["volts_applied"][-1] == 0.0
    assert np.all(ticks["fault"][:-1] == 0)
    summary = open_log(log_path).summary
    assert [f["name"] for f in summary["faults"]] == ["owner_died"], summary
    assert "went away" in summary["reason"] and summary["ticks_logged"] == len(ticks)


def _pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def test_a_backend_that_cannot_open_is_a_clear_error_at_start() -> None:
    from labd.core.errors import BackendNotFoundError

    rig = LoopProcess(load_config(), "warp-drive")
    with pytest.raises(BackendNotFoundError, match="unknown backend 'warp-drive'"):
        rig.start()
    assert not rig.alive
    rig.close()


def _poll_until(proc: Any, stop: threading.Event) -> None:
    while not stop.is_set():
        proc.is_alive()  # waitpid(WNOHANG), as the supervisor's rig.alive does


def test_a_killed_process_is_named_by_its_signal_while_another_thread_reaps_it() -> None:
    # the daemon's supervisor asks is_alive() every 10 ms while the rig's watcher describes the death:
    # two threads reap the same child, and the one that loses must still learn how it died
    ctx = mp.get_context("spawn")
    for _ in range(10):
        proc = ctx.Process(target=time.sleep, args=(60.0,), daemon=True)
        proc.start()
        stop = threading.Event()
        poller = threading.Thread(target=_poll_until, args=(proc, stop))
        poller.start()
        try:
            os.kill(proc.pid, signal.SIGKILL)
            wait([proc.sentinel])
            assert describe_exit(proc) == "killed by SIGKILL"
        finally:
            stop.set()
            poller.join()
            proc.join(5.0)
