"""Every in-loop safety check latches a fault and writes 0 V in the same tick (docs/loop.md, Safety).

Runs are real: the simulator (or a small Backend subclass of it that really produces bad data) in
the real loop, logging through the real ring and writer; the log is read back.
"""

from __future__ import annotations

import errno
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hw.base import Sample, StatusFlags
from hw.sim import CartSimBackend, SimBackend
from labd.config import LabConfig, backend_setup, load_config
from labd.core.errors import ControllerFault, HardwareError
from labd.loop import Ctl, LoopControl, execute_run
from labd.loopproc import open_run_log, run_in_process
from labd.runs import RunSpec, RunState, VoltageProfile, resolve_run
from labd.safety import FaultCode, SafetyMonitor
from logs.reader import open_log

FAST = ["sim.clock='simulated'"]


def _run(
    tmp_path: Path, spec: RunSpec, overrides: list[str] | None = None, backend: Any = None
) -> tuple[Any, np.ndarray, list[Any], Any]:
    cfg = load_config(overrides=FAST + (overrides or []))
    spec.out = tmp_path / "run.mcap"
    if spec.realtime is None:
        spec.realtime = False
    bk = (backend or SimBackend).from_setup(backend_setup(cfg))
    try:
        result = run_in_process(cfg, spec, backend=bk)
        applied_after = bk.applied_volts if isinstance(bk, SimBackend) else None
    finally:
        bk.close()
    log = open_log(result.log_path)
    return result, log.ticks(), log.events(), applied_after


def _assert_faulted_at_last_tick(result: Any, ticks: np.ndarray, events: list[Any], code: FaultCode) -> None:
    assert result.state is RunState.FAILED
    assert [f["name"] for f in result.summary["faults"]] == [code.label]
    assert result.summary["ticks_logged"] == result.summary["ticks"] == len(ticks)
    # the fault tick itself carries the code and 0 V; every tick before it had no fault
    assert ticks["fault"][-1] == int(code)
    assert ticks["volts_applied"][-1] == 0.0
    assert np.all(ticks["fault"][:-1] == 0)
    fault_events = [e for e in events if e.kind == "fault"]
    assert len(fault_events) == 1 and fault_events[0].payload["name"] == code.label


def test_travel_limit_includes_braking_distance(tmp_path: Path) -> None:
    # 4 V open loop pushes the cart at ~1.5 m/s² until the predicted stop point passes the limit
    spec = RunSpec(kind="friction_ramp", profile=VoltageProfile(((3.0, 4.0, 4.0),)))
    result, ticks, events, applied_after = _run(tmp_path, spec, ["safety.travel_limit_m=0.1"])
    _assert_faulted_at_last_tick(result, ticks, events, FaultCode.TRAVEL_LIMIT)
    assert ticks["volts_applied"][-2] == pytest.approx(4.0)  # commanding until that very tick
    assert applied_after == 0.0
    decel = 3.0  # safety.braking_decel_mps2 default
    x, v = ticks["x_m"], ticks["dx_hat_mps"]
    stop = x + v * np.abs(v) / (2 * decel)
    assert abs(stop[-1]) > 0.1 >= abs(stop[-2])
    # the braking term mattered: the cart itself was still well inside the limit
    assert abs(x[-1]) < 0.1 - 0.005


def test_pendulum_limit_in_a_balancing_run(tmp_path: Path) -> None:
    # no feedback at all (linear law, zero gains): the pendulum falls from 0.05 rad
    overrides = [
        "controller.kind='linear'",
        "controller.linear.gains=[0.0, 0.0, 0.0, 0.0]",
        "antistiction.enabled=false",
        "sim.initial.pendulum_angle_rad=0.05",
    ]
    result, ticks, events, applied_after = _run(tmp_path, RunSpec(duration_s=5.0), overrides)
    _assert_faulted_at_last_tick(result, ticks, events, FaultCode.PENDULUM_LIMIT)
    assert abs(ticks["theta_rad"][-1]) > 0.6 >= abs(ticks["theta_rad"][-2])
    assert applied_after == 0.0


class _NanAt:
    """The real pipeline, except that from tick ``k`` its command is NaN (or it raises)."""

    def __init__(self, inner: Any, k: int, mode: str) -> None:
        self.inner, self.k, self.mode, self.n = inner, k, mode, 0
        self.record = inner.record

    def __getattr__(self, name: str) -> Any:  # layout, m, observe_state …: the real pipeline's
        return getattr(self.inner, name)

    def reset(self) -> None:
        self.inner.reset()
        self.n = 0

    def observe(self, counts: Any, applied: Any) -> None:
        self.inner.observe(counts, applied)

    def control(self, t_s: float) -> list[float]:
        self.n += 1
        v: list[float] = self.inner.control(t_s)
        if self.n > self.k:
            if self.mode == "nan":
                return [math.nan]
            raise ControllerFault("singular K_D")
        return v


def _run_with_pipeline(tmp_path: Path, mode: str) -> tuple[Any, np.ndarray, list[Any], float]:
    from labd.assembly import build_pipeline

    cfg = load_config(overrides=FAST)
    run = resolve_run(cfg, RunSpec(duration_s=2.0, realtime=False, out=tmp_path / "run.mcap"))
    bk = SimBackend.from_setup(backend_setup(run.config))
    ring, writer = open_run_log(run, backend_name="sim")
    from labd.loopproc import ActiveRun, close_run_log

    try:
        outcome = execute_run(
            run, bk, ring, LoopControl(), pipeline=_NanAt(build_pipeline(run.config), 100, mode)
        )
        applied_after = bk.applied_volts
    finally:
        bk.close()
    result = close_run_log(ActiveRun(run, ring, writer), dict(outcome.summary), outcome.state)
    log = open_log(result.log_path)
    return result, log.ticks(), log.events(), applied_after


def test_non_finite_command(tmp_path: Path) -> None:
    result, ticks, events, applied_after = _run_with_pipeline(tmp_path, "nan")
    _assert_faulted_at_last_tick(result, ticks, events, FaultCode.NON_FINITE)
    assert len(ticks) == 101 and math.isnan(ticks["volts_cmd"][-1])
    assert ticks["volts_applied"][-2] != 0.0
    assert applied_after == 0.0


def test_controller_fault(tmp_path: Path) -> None:
    result, ticks, events, applied_after = _run_with_pipeline(tmp_path, "raise")
    _assert_faulted_at_last_tick(result, ticks, events, FaultCode.CONTROLLER)
    assert "singular K_D" in result.summary["faults"][0]["message"]
    assert applied_after == 0.0


class StaleSim(CartSimBackend):
    """From sample 200 on, the DAQ side stops updating: every read repeats the last sample."""

    def _read(self) -> Sample:
        if getattr(self, "_frozen", None) is not None:
            return self._frozen
        s = super()._read()
        if s.seq >= 200:
            self._frozen = s
        return s


class GapSim(CartSimBackend):
    """Sample 150 is lost: the sequence number skips one."""

    def _read(self) -> Sample:
        s = super()._read()
        if s.seq >= 150:
            return Sample(s.t_ns, s.seq + 1, (s.counts[0], s.counts[1]), s.status)
        return s


class WatchdogSim(CartSimBackend):
    """The DAQ reports its watchdog fired at sample 120."""

    def _read(self) -> Sample:
        s = super()._read()
        if s.seq >= 120:
            return Sample(s.t_ns, s.seq, (s.counts[0], s.counts[1]), s.status | StatusFlags.WATCHDOG)
        return s


@pytest.mark.parametrize(
    ("backend", "code", "n_ticks"),
    [
        (StaleSim, FaultCode.STALE_SAMPLE, 202),
        (GapSim, FaultCode.SEQUENCE, 151),
        (WatchdogSim, FaultCode.BACKEND_STATUS, 121),
    ],
)
def test_bad_samples(tmp_path: Path, backend: type[SimBackend], code: FaultCode, n_ticks: int) -> None:
    result, ticks, events, applied_after = _run(tmp_path, RunSpec(duration_s=2.0), backend=backend)
    _assert_faulted_at_last_tick(result, ticks, events, code)
    assert len(ticks) == n_ticks
    assert applied_after == 0.0


def test_stale_samples_allowed_by_config(tmp_path: Path) -> None:
    result, ticks, _, _ = _run(
        tmp_path, RunSpec(duration_s=1.0), ["safety.stale_samples_allowed=5"], backend=StaleSim
    )
    assert result.summary["faults"][0]["name"] == "stale_sample"
    assert len(ticks) == 202 + 5


class UnpluggedSim(CartSimBackend):
    """The DAQ's link goes while sample 150 is read: a HardwareError, as the CAN backend raises."""

    def _read(self) -> Sample:
        s = super()._read()
        if s.seq >= 150:
            raise HardwareError("the link to the DAQ is gone")
        return s


class PortErrorSim(CartSimBackend):
    """The port itself fails (EIO) from sample 100 on: a plain OSError, not a LabError."""

    def _read(self) -> Sample:
        s = super()._read()
        if s.seq >= 100:
            raise OSError(errno.EIO, "Input/output error")
        return s


class AmplifierGoneSim(CartSimBackend):
    """Every write from the 90th on fails with EIO, the zero command and the disarm's included."""

    writes = 0

    def _write(self, command: Any) -> None:
        self.writes += 1
        if self.writes >= 90:
            raise OSError(errno.EIO, "Input/output error")
        super()._write(command)


@pytest.mark.parametrize(
    ("backend", "words", "n_ticks"),
    [
        (UnpluggedSim, "read failed: the link to the DAQ is gone", 151),
        (PortErrorSim, "read failed: [Errno 5] Input/output error", 101),
        (AmplifierGoneSim, "write failed: [Errno 5] Input/output error", 90),
    ],
)
def test_a_backend_that_raises_mid_run_is_a_hardware_fault_at_zero_volts(
    tmp_path: Path, backend: type[SimBackend], words: str, n_ticks: int
) -> None:
    result, ticks, events, applied_after = _run(tmp_path, RunSpec(duration_s=2.0), backend=backend)
    _assert_faulted_at_last_tick(result, ticks, events, FaultCode.HARDWARE)
    assert result.summary["faults"][0]["message"] == words
    assert result.summary["stop_reason"] == "hardware"
    assert len(ticks) == n_ticks
    assert ticks["volts_applied"][-2] != 0.0  # it was driving the cart until then
    assert applied_after == 0.0  # the sim's output (what the amplifier would drive) is 0 V


class ShortSampleSim(CartSimBackend):
    """From sample 120 on, a sample carries one encoder count for a two-encoder rig (a backend bug
    the loop's own code trips over: an exception that is nobody's named fault)."""

    def _read(self) -> Sample:
        s = super()._read()
        if s.seq >= 120:
            return Sample(s.t_ns, s.seq, (s.counts[0],), s.status)
        return s


def test_an_unexpected_exception_inside_the_loop_is_an_internal_fault_at_zero_volts(tmp_path: Path) -> None:
    result, ticks, events, applied_after = _run(tmp_path, RunSpec(duration_s=2.0), backend=ShortSampleSim)
    assert result.state is RunState.FAILED and result.summary["stop_reason"] == "internal error"
    [fault] = result.summary["faults"]
    assert fault["name"] == "internal" and fault["message"].startswith("IndexError")
    assert len(ticks) == 120 and np.all(ticks["fault"] == 0)  # the 120 good ticks, then it stopped
    assert fault["t_s"] == pytest.approx(120 / 400)  # where it stopped, not t = 0
    assert [e.payload["name"] for e in events if e.kind == "fault"] == ["internal"]
    assert applied_after == 0.0


class EstopAtSim(CartSimBackend):
    """Raises the owner's e-stop flag while sample 80 is being read (as the daemon would)."""

    control: LoopControl

    def _read(self) -> Sample:
        s = super()._read()
        if s.seq == 80:
            self.control.request(Ctl.ESTOP)
        return s


def test_estop_flag_gives_zero_volts_in_the_same_tick(tmp_path: Path) -> None:
    cfg = load_config(overrides=FAST)
    control = LoopControl()
    bk = EstopAtSim.from_setup(backend_setup(cfg))
    bk.control = control
    try:
        result = run_in_process(
            cfg, RunSpec(duration_s=2.0, realtime=False, out=tmp_path / "e.mcap"), backend=bk, control=control
        )
        assert bk.applied_volts == 0.0
    finally:
        bk.close()
    ticks = open_log(result.log_path).ticks()
    assert result.state is RunState.ABORTED
    assert result.summary["faults"][0]["name"] == "estop"
    assert len(ticks) == 81 and ticks["fault"][-1] == FaultCode.ESTOP and ticks["volts_applied"][-1] == 0.0
    assert control[Ctl.ESTOP_DONE_NS] > 0


class SlowReadSim(CartSimBackend):
    """From sample 100 on, each read stalls for two periods (a stuck transport)."""

    def _read(self) -> Sample:
        import time

        s = super()._read()
        if s.seq >= 100:
            time.sleep(2 * self.period_s)
        return s


@pytest.mark.realtime
def test_repeated_overruns_fault_under_the_fault_policy(tmp_path: Path) -> None:
    spec = RunSpec(duration_s=1.0, realtime=True)
    overrides = ["loop.overrun_policy='fault'", "loop.max_consecutive_late=3", "loop.rate_hz=200"]
    result, ticks, events, applied_after = _run(tmp_path, spec, overrides, backend=SlowReadSim)
    _assert_faulted_at_last_tick(result, ticks, events, FaultCode.OVERRUN)
    period_ns = 5_000_000
    assert np.all(ticks["lateness_ns"][-3:] > period_ns // 2)
    assert applied_after == 0.0


@pytest.mark.realtime
def test_repeated_overruns_warn_under_the_warn_policy(tmp_path: Path) -> None:
    spec = RunSpec(duration_s=0.75, realtime=True)
    overrides = ["loop.max_consecutive_late=3", "loop.rate_hz=200"]
    result, ticks, events, _ = _run(tmp_path, spec, overrides, backend=SlowReadSim)
    assert result.state is RunState.DONE and result.summary["faults"] == []
    assert len(ticks) == 150 and result.summary["late_ticks"] >= 40
    warnings = [e for e in events if e.kind == "overrun"]
    assert len(warnings) == 1 and warnings[0].payload["consecutive_late"] == 3  # once per streak


# --- the clamp and the slew limit --------------------------------------------------------------------


def test_clamp_and_slew_limit_in_a_run(tmp_path: Path) -> None:
    # a 6 V step, clamped to 2 V and slewed at 100 V/s (0.25 V per 400 Hz tick)
    spec = RunSpec(kind="sysid_step", profile=VoltageProfile(((0.5, 6.0, 6.0),)), on_blocks=True)
    result, ticks, _, _ = _run(tmp_path, spec, ["safety.max_volts=6.5", "safety.slew_v_per_s=100"])
    v = ticks["volts_applied"]
    np.testing.assert_allclose(v[:24], 0.25 * np.arange(1, 25))
    assert np.all(ticks["saturated"][:23] == 1) and np.all(ticks["saturated"][23:] == 0)
    np.testing.assert_allclose(v[24:-1], 6.0)
    assert v[-1] == 0.0  # the run's last command: 0 V (no slew limit on the way to 0 V)
    assert result.state is RunState.DONE


def test_clamp_in_a_closed_loop_run(tmp_path: Path) -> None:
    _, ticks, _, _ = _run(tmp_path, RunSpec(duration_s=3.0), ["safety.max_volts=0.3"])
    cmd, v, sat = ticks["volts_cmd"], ticks["volts_applied"], ticks["saturated"]
    ok = ticks["fault"] == 0
    big = ok & (np.abs(cmd) > 0.3)
    assert big.sum() > 10  # the law asked for more than the clamp allows
    np.testing.assert_array_equal(v[big], 0.3 * np.sign(cmd[big]))
    assert np.all(sat[big] == 1)
    small = ok & ~big
    np.testing.assert_array_equal(v[small], cmd[small])
    assert np.all(sat[small] == 0)
    assert np.max(np.abs(v)) <= 0.3


def test_safety_monitor_clamp_slew_and_latch() -> None:
    cfg = LabConfig()
    cfg.safety.max_volts = 10.0
    cfg.safety.slew_v_per_s = 4000.0
    mon = _cart_monitor(cfg, balancing=True)
    assert mon.limit([3.0], 0.0) == [3.0] and mon.saturated == 0
    assert mon.limit([12.0], 0.0) == [7.0] and mon.saturated == 1  # slew: +4 V per ms
    assert mon.limit([12.0], 0.0) == [10.0] and mon.saturated == 1  # clamp
    assert mon.limit([-12.0], 0.0) == [6.0]  # slew going down too
    assert mon.check_state((0.2, 0.0), (1.0, 0.0), 0.0) == 0  # stops at 0.2 + 1/6 = 0.367 m
    assert mon.check_state((0.3, 0.0), (1.0, 0.0), 0.1) == FaultCode.TRAVEL_LIMIT  # would stop at 0.467 m
    assert mon.limit([5.0], 0.1) == [0.0]  # latched: 0 V whatever the command
    assert mon.check_state((0.0, 0.7), (0.0, 0.0), 0.2) == FaultCode.TRAVEL_LIMIT  # first fault stays
    assert mon.fault is not None and mon.fault.t_s == 0.1


def test_pendulum_limit_only_in_balancing_runs() -> None:
    cfg = LabConfig()
    assert _cart_monitor(cfg, balancing=False).check_state((0.0, 3.0), (0.0, 0.0), 0.0) == 0
    assert (
        _cart_monitor(cfg, balancing=True).check_state((0.0, -0.61), (0.0, 0.0), 0.0)
        == FaultCode.PENDULUM_LIMIT
    )


def _cart_monitor(cfg: LabConfig, *, balancing: bool) -> SafetyMonitor:
    from labd.safety import guards_for
    from rigs.cart import LabCartRig

    rig = LabCartRig(cfg.rig.plant)
    guards = guards_for(rig, cfg.safety, balancing=balancing)
    return SafetyMonitor(cfg.safety, period_s=1e-3, guards=guards, n_axes=2, n_inputs=1)


@pytest.mark.realtime
def test_log_writer_death_faults_the_run_and_leaves_a_recoverable_log(tmp_path: Path) -> None:
    from labd.loopproc import ActiveRun, close_run_log
    from logs.recover import recover_log

    cfg = load_config(overrides=[*FAST, "loop.ring_seconds=1.0"])
    run = resolve_run(cfg, RunSpec(duration_s=5.0, rate_hz=2000.0, realtime=True, out=tmp_path / "w.mcap"))
    bk = SimBackend.from_setup(backend_setup(run.config))
    ring, writer = open_run_log(run, backend_name="sim")
    try:
        import threading
        import time

        armed = threading.Event()

        def kill_during_the_run() -> None:
            if armed.wait(30):
                time.sleep(0.5)
                writer.kill()  # the writer dies 0.5 s into the run

        # started before the run: a thread the loop started would inherit its CPU and SCHED_FIFO and,
        # at the loop's priority, never run beside it
        killer = threading.Thread(target=kill_during_the_run, daemon=True)
        killer.start()
        outcome = execute_run(run, bk, ring, LoopControl(), on_armed=lambda info: armed.set())
        killer.join()
        applied_after = bk.applied_volts
    finally:
        bk.close()
    assert outcome.state is RunState.FAILED
    fault = outcome.faults[0]
    assert fault.code is FaultCode.LOG and "writer process is gone" in fault.message
    # noticed by the loop's ~10 Hz housekeeping, long before the 1 s ring would have overflowed
    assert 0.5 <= fault.t_s < 0.5 + 0.25
    assert ring.produced < ring.consumed + ring.capacity and outcome.ticks == ring.produced
    written_by_writer = ring.consumed
    assert applied_after == 0.0
    result = close_run_log(ActiveRun(run, ring, writer), dict(outcome.summary), outcome.state)
    assert result.summary["ticks_logged"] is None and "log_error" in result.summary
    recovered = recover_log(tmp_path / "w.mcap", tmp_path / "w-recovered.mcap")
    ticks = open_log(tmp_path / "w-recovered.mcap").ticks()
    # what the writer had flushed before it died: a prefix of the run, tick by tick
    assert 0 < len(ticks) <= written_by_writer and recovered.ticks == len(ticks)
    np.testing.assert_array_equal(ticks["seq"], np.arange(len(ticks)))
