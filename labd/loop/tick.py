"""The fixed-rate loop: the only caller of the backend and the controllers during a run.

Each tick: wait for the tick (host deadline, DAQ sample, or not at all on a simulated clock) → read the
sample → :meth:`ControlPipeline.observe` (counts → x, θ → observer) → desired trajectory and law
(:meth:`ControlPipeline.control`, or the open-loop :class:`~labd.runs.VoltageProfile`) → safety
(:class:`~labd.safety.SafetyMonitor`: limits, clamp, slew) → write volts → hand the tick record to the
log ring. Every exit path — the end of the run, a fault, a stop request, an exception, SIGTERM or
SIGINT — leaves 0 V written (``try/finally`` around the ticks, then ``backend.disarm()``).

:func:`execute_run` runs one resolved run in the calling process; :mod:`labd.loopproc` calls it inside the
rig's own process, ``labd run trajectory --fast`` may call it in the command's own process."""

from __future__ import annotations

import array
import bisect
import gc
import math
import os
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any

import numpy as np

from hw.base import Backend, Clock
from labd.core.errors import ConfigError, ControllerFault, LabError, LogError
from labd.loop.control import LATENESS_BUCKETS_NS, RUN_STATES, Ctl, LoopControl
from labd.loop.pacing import Pacing, choose_pacing, loop_cpu, loop_sched_fifo, tune_process, untune_process
from labd.loop.signals import LoopSignals, _Wake
from labd.runs import ResolvedRun, RunState
from labd.safety import Fault, FaultCode, SafetyMonitor, guards_for
from logs.ring import TickRing

#: consecutive one-period-spaced late DAQ samples after which the lateness floor follows the DAQ's grid
REANCHOR_SAMPLES = 4


@dataclass
class LoopOutcome:
    """How the ticks ended (the owner adds the log's numbers to :attr:`summary`)."""

    state: RunState
    ticks: int
    faults: list[Fault]
    stop_reason: str
    summary: dict[str, Any]
    pacing: Pacing
    measured_work_us: float | None = None


class RunRefused(ConfigError):
    """A run that cannot be paced (impossible rate) was refused before arming."""


def measure_work_ns(pipeline: Any, backend: Backend, *, open_loop: bool, n: int = 200) -> tuple[float, float]:
    """Median per-tick work (ns) of the controller and of a read, measured before arming.

    Reads are only measured on a simulated clock (a read there does no waiting); the backend must be
    re-configured afterwards to start from t = 0.
    """
    perf = time.perf_counter_ns
    zero_in = [0.0] * pipeline.m
    ctrl: list[int] = []
    t_s = 0.0
    dt = backend.period_s
    for i in range(n):
        counts = [i % 3] + [0] * (pipeline.n_sensors - 1)
        t0 = perf()
        pipeline.observe(counts, zero_in)
        if not open_loop:
            with suppress(ControllerFault):
                pipeline.control(t_s)
        ctrl.append(perf() - t0)
        t_s += dt
    pipeline.reset()
    reads: list[int] = []
    if backend.clock is Clock.SIMULATED:
        for _ in range(min(n, 100)):
            t0 = perf()
            backend.read()
            reads.append(perf() - t0)
    return float(statistics.median(ctrl)), float(statistics.median(reads)) if reads else 0.0


class _RunLoop:
    """The state of one run's ticks; :meth:`run` is the hot loop."""

    def __init__(
        self,
        run: ResolvedRun,
        backend: Backend,
        pipeline: Any,
        ring: TickRing,
        control: LoopControl,
        signals: LoopSignals,
        pacing: Pacing,
        owner_pid: int | None = None,
    ) -> None:
        self.owner_pid = owner_pid
        self.run_ = run
        self.backend = backend
        self.pipeline = pipeline
        self.ring = ring
        self.control = control
        self.signals = signals
        self.pacing = pacing
        cfg = run.config
        rig = run.rig
        self.rig = rig
        self.safety = SafetyMonitor(
            cfg.safety,
            period_s=run.period_s,
            guards=guards_for(
                rig,
                cfg.safety,
                balancing=run.kind.balancing and not run.spec.on_blocks,
                travel_checked=not run.spec.on_blocks,
            ),
            n_axes=rig.n,
            n_inputs=rig.m,
        )
        n = run.n_ticks
        self.lateness = array.array("q", bytes(8 * n))
        self.work = array.array("q", bytes(8 * n))
        self.ticks = 0
        self.stop_reason = "completed"
        self.state = RunState.DONE
        self.late_ticks = 0
        self.sum_sq_err = 0.0
        self.max_abs_err = 0.0
        self.max_abs_q = [0.0] * rig.n
        self.max_abs_cmd = [0.0] * rig.m
        self.overrun_events = 0
        self.daq_gap_ticks = 0
        self.tracker = None if run.kind.open_loop else rig.run_tracker(ring.schema)

    # the hot loop: locals for everything touched per tick
    def run(self) -> None:
        run = self.run_
        rig = self.rig
        schema = self.ring.schema
        owner_pid = self.owner_pid
        getppid = os.getppid
        backend = self.backend
        read = backend.read
        write = backend.write
        pipeline = self.pipeline
        observe = pipeline.observe
        observe_state = pipeline.observe_state
        control_law = pipeline.control
        record = pipeline.record
        supervisor = pipeline.supervisor  # the simplex supervisor's switch events go on /events
        profile = run.spec.profile
        open_loop = run.kind.open_loop
        ring = self.ring
        push = ring.push
        safety = self.safety
        check_sample = safety.check_sample
        check_state = safety.check_state
        limit = safety.limit
        words = self.control.words
        signals = self.signals
        lateness_arr = self.lateness
        work_arr = self.work
        hist_index = bisect.bisect_right
        buckets = LATENESS_BUCKETS_NS
        perf = time.perf_counter_ns
        mono = time.monotonic_ns
        sleep = time.sleep
        isfinite = math.isfinite
        cfg = run.config
        n_ticks = run.n_ticks
        period_ns = run.period_ns
        half_period_ns = period_ns // 2
        spin_ns = int(cfg.loop.spin_us * 1000)
        host = self.pacing is Pacing.HOST
        daq = self.pacing is Pacing.DAQ
        fast = self.pacing is Pacing.SIMULATED
        overrun_fault = cfg.loop.overrun_policy == "fault"
        max_late = cfg.loop.max_consecutive_late
        ramp_ticks = max(1, round(cfg.safety.stop_ramp_s * run.rate_hz))
        capacity_margin = ring.capacity - 128
        ATT, ESTOP, STOP, ABORT, LOGF = (
            int(Ctl.ATTENTION),
            int(Ctl.ESTOP),
            int(Ctl.STOP),
            int(Ctl.ABORT),
            int(Ctl.LOG_FAULT),
        )
        LIVE_SEQ = int(Ctl.LIVE_SEQ)
        HIST = int(Ctl.HIST)
        # record layout (the rig's schema)
        n_axes, n_in = rig.n, rig.m
        layout = pipeline.layout
        row: list[float | int] = [0] * len(schema.fields)
        idx = schema.index
        I_T, I_SEQ, I_STATUS = idx("t_ns"), idx("seq"), idx("status")
        n_counts = len(schema.counts)
        c0 = idx(schema.counts[0])
        counts_slice = slice(c0, c0 + n_counts)
        # the simulator's own fields (auxiliary states, disturbances): only a simulated run has them
        n_sim = len(schema.sim_fields)
        sim_slice = slice(len(schema.names) - n_sim, len(schema.names))
        cs = schema.control_slice
        base = cs.start
        I_LAW = [base + i for i in layout.law]
        I_AS = [base + i for i in layout.feedforward]
        I_CMD = [base + i for i in layout.command]
        I_APPLIED = [idx(a) for a in schema.applied]
        a0 = I_APPLIED[0]
        applied_slice = slice(a0, a0 + n_in)
        I_SAT, I_FAULT = idx("saturated"), idx("fault")
        I_LATE, I_READ, I_OBS, I_CTRL, I_WRITE, I_LOG = (
            idx(k) for k in ("lateness_ns", "read_ns", "observe_ns", "control_ns", "write_ns", "log_ns")
        )
        R_Q, R_QD = layout.position, layout.desired
        q_slice, dq_slice = slice(0, n_axes), slice(n_axes + 1, 3 * n_axes, 2)  # controllers.base layout
        R_ERR = [(R_Q[i], R_QD[i]) for i in (rig.axis_index(a) for a in rig.tracking_axes)]
        # the rig's own summary figures (None for most rigs: nothing per tick)
        tracker = self.tracker
        track = tracker.add if tracker is not None else None
        # live words: (word, record index) for the owner's live field names this rig has
        live = self.control.live_slots(schema)

        zero_cmd = [0.0] * n_in
        applied = zero_cmd
        volts_cmd = zero_cmd
        log_ns = 0
        t0_sample: int | None = None
        last_sample = None
        late_run = 0
        late_ticks = 0
        sum_sq_err = 0.0
        max_abs_err = 0.0
        max_q = self.max_abs_q
        max_cmd = self.max_abs_cmd
        W_T_S = int(Ctl.T_S)
        W_TICKS, W_LATE, W_LAT_LAST, W_WORK_LAST = (
            int(Ctl.TICKS),
            int(Ctl.LATE_TICKS),
            int(Ctl.LATENESS_LAST_NS),
            int(Ctl.WORK_LAST_NS),
        )
        last_tick = n_ticks - 1
        housekeeping_ticks = max(1, round(0.1 * run.rate_hz))
        next_housekeeping = housekeeping_ticks
        stopping = False
        ramp_left = 0
        ramp_volts = [0.0] * n_in
        min_offset = 1 << 62
        # DAQ pacing: samples arriving one period apart but all late against the floor mean the DAQ's
        # grid moved (a gap); after REANCHOR_SAMPLES of them the floor follows, and the gap counts once
        shifted = 0
        shifted_min = 1 << 62
        prev_read = 0
        gap_ticks = 0
        spacing_lo, spacing_hi = 0.75 * period_ns, 1.25 * period_ns
        max_lateness = 0
        t0 = perf() + 2 * period_ns if host else perf()
        deadline = t0
        k = 0
        while k < n_ticks:
            # --- wait for the tick --------------------------------------------------------------
            if host:
                now = perf()
                woke = False
                if now < deadline - spin_ns:
                    try:
                        signals.sleeping = True
                        sleep((deadline - spin_ns - now) * 1e-9)
                        signals.sleeping = False
                    except _Wake:
                        woke = True  # e-stop or signal: run this tick now
                if not woke:
                    while perf() < deadline:
                        pass
            t_wake = perf()
            # --- read --------------------------------------------------------------------------
            try:
                sample = read()
            except Exception as err:  # whatever the backend raises (a LabError, an OSError of its port …)
                # the fault goes on a tick of its own, with 0 on every input, like any other fault
                t_s = (last_sample.t_ns - (t0_sample or 0)) * 1e-9 + run.period_s if last_sample else 0.0
                code = safety.latch(FaultCode.HARDWARE, t_s, f"read failed: {err}")
                _zero(backend)
                if last_sample is not None:
                    row[I_T] = round(t_s * 1e9)
                row[I_STATUS] = 0
                for j in range(n_in):
                    row[I_CMD[j]] = 0.0
                row[applied_slice] = zero_cmd
                row[I_SAT] = 0
                row[I_FAULT] = code
                row[I_LATE] = row[I_READ] = row[I_OBS] = row[I_CTRL] = row[I_WRITE] = 0
                with suppress(LogError):
                    push(row)
                k += 1
                self.state = RunState.FAILED
                self.stop_reason = FaultCode.HARDWARE.label
                break
            t_read = perf()
            last_sample = sample
            if t0_sample is None:
                t0_sample = sample.t_ns
            t_ns = sample.t_ns - t0_sample
            t_s = t_ns * 1e-9
            if host:
                lateness = t_wake - deadline
                if lateness > period_ns:
                    deadline = t_wake  # behind by more than a period: re-anchor rather than burst
            elif daq:
                # lateness against the DAQ's own sample grid: the host's offset from the sample time,
                # above the smallest offset seen (the transport's fixed latency)
                offset = t_read - sample.t_ns
                if offset < min_offset:
                    min_offset = offset
                lateness = offset - min_offset
                if lateness > half_period_ns and spacing_lo <= t_read - prev_read <= spacing_hi:
                    shifted += 1
                    if offset < shifted_min:
                        shifted_min = offset
                    if shifted >= REANCHOR_SAMPLES:
                        gap_ticks += round((shifted_min - min_offset) / period_ns)
                        shift_us = (shifted_min - min_offset) / 1000
                        ring.push_event("daq_gap", {"t_s": t_s, "shift_us": shift_us})
                        min_offset = shifted_min
                        lateness = offset - min_offset
                        shifted, shifted_min = 0, 1 << 62
                else:
                    shifted, shifted_min = 0, 1 << 62
                prev_read = t_read
            else:
                lateness = 0
            status = int(sample.status)
            code = check_sample(sample.seq, sample.t_ns, status, t_s)
            if lateness > half_period_ns:
                late_ticks += 1
                late_run += 1
                if late_run == max_late:
                    if overrun_fault:
                        code = safety.latch(
                            FaultCode.OVERRUN,
                            t_s,
                            f"{late_run} consecutive late ticks (> {half_period_ns / 1000:.0f} µs late)",
                        )
                    else:
                        self.overrun_events += 1
                        ring.push_event(
                            "overrun",
                            {"t_s": t_s, "consecutive_late": late_run, "lateness_us": lateness / 1000},
                        )
            else:
                late_run = 0
            # --- observe -----------------------------------------------------------------------
            counts = sample.counts
            if sample.state is None:
                observe(counts, applied)
            else:  # a simulator in exact-state mode: the law sees the plant's true state
                observe_state(sample.state[:n_axes], sample.state[n_axes:])
            if not code:
                code = check_state(record[q_slice], record[dq_slice], t_s)
            t_obs = perf()
            # --- control -----------------------------------------------------------------------
            if open_loop:
                volts_cmd = [profile.volts_at(t_s) if profile is not None else 0.0, *zero_cmd[1:]]
            elif not code:
                try:
                    volts_cmd = control_law(t_s)
                except ControllerFault as err:
                    volts_cmd = zero_cmd
                    code = safety.latch(FaultCode.CONTROLLER, t_s, f"controller fault: {err}")
            else:
                volts_cmd = zero_cmd
            # requests from the owner (one load when there are none)
            if words[ATT]:
                if words[ESTOP]:
                    code = safety.latch(FaultCode.ESTOP, t_s, "e-stop")
                if words[ABORT] and not code:
                    self.stop_reason = f"signal {signals.signal_name}" if signals.signal_name else "abort"
                    self.state = RunState.ABORTED
                    ramp_left = 0
                    stopping = True
                if words[LOGF] and not code:
                    code = safety.latch(FaultCode.LOG, t_s, "the log writer failed")
                if words[STOP] and not stopping:
                    stopping = True
                    ramp_left = ramp_ticks
                    ramp_volts = [abs(a) for a in applied]
                    self.stop_reason = "stop requested"
                    self.state = RunState.ABORTED
            if not k & 31 and not code:  # a few times per 32 ticks is plenty for these
                if ring.writer_failed:
                    code = safety.latch(FaultCode.LOG, t_s, "the log writer failed (full disk?)")
                elif owner_pid is not None and getppid() != owner_pid:
                    code = safety.latch(FaultCode.OWNER_DIED, t_s, f"the owner (pid {owner_pid}) died")
            if k >= next_housekeeping and not code:
                # ~10 Hz: a writer killed outright never sets writer_failed (the ring would take
                # seconds to overflow), and bus garbage the backend counted belongs on /events
                next_housekeeping = k + housekeeping_ticks
                if not ring.writer_alive():
                    code = safety.latch(FaultCode.LOG, t_s, "the log writer process is gone")
                for kind, payload in backend.pop_events():
                    ring.push_event(kind, payload)
                if supervisor is not None and supervisor.events:
                    for kind, payload in supervisor.pop_events():
                        ring.push_event(kind, payload)
            if stopping and not code:
                if not all(isfinite(v) for v in volts_cmd):
                    applied = limit(volts_cmd, t_s)  # latches NON_FINITE, 0 V
                elif ramp_left <= 1:
                    applied = safety.zero()  # the end of the ramp, or an abort: 0 V now, no slew
                else:
                    frac = (ramp_left - 1) / ramp_ticks
                    ramped = []
                    for v, r in zip(volts_cmd, ramp_volts, strict=True):
                        env = r * frac
                        ramped.append(v if -env <= v <= env else math.copysign(env, v))
                    applied = limit(ramped, t_s)
                ramp_left -= 1
            else:
                applied = limit(volts_cmd, t_s)
                if k == last_tick:
                    applied = safety.zero()  # the run's last command is 0 V, and the log shows it
            code = safety.code
            t_ctrl = perf()
            # --- write -------------------------------------------------------------------------
            try:
                write(applied)
            except Exception as err:  # whatever the backend raises: a hardware fault, never "internal"
                code = safety.latch(FaultCode.HARDWARE, t_s, f"write failed: {err}")
                applied = zero_cmd
            t_write = perf()
            if code and words[ESTOP] and not words[Ctl.ESTOP_DONE_NS]:
                words[Ctl.ESTOP_DONE_NS] = float(mono())
            # --- the tick record ---------------------------------------------------------------
            row[I_T] = t_ns
            row[I_SEQ] = sample.seq
            row[counts_slice] = counts
            row[I_STATUS] = status
            row[cs] = record
            if n_sim:
                row[sim_slice] = _sim_values(sample.sim, n_sim)
            if open_loop:
                for j in range(n_in):
                    row[I_LAW[j]] = volts_cmd[j]
                    row[I_AS[j]] = 0.0
                    row[I_CMD[j]] = volts_cmd[j]
            else:
                for j in range(n_in):
                    row[I_CMD[j]] = volts_cmd[j]  # what the loop got (NaN included), also when skipped
            row[applied_slice] = applied
            row[I_SAT] = safety.saturated
            row[I_FAULT] = code
            row[I_LATE] = lateness
            row[I_READ] = t_read - t_wake
            row[I_OBS] = t_obs - t_read
            row[I_CTRL] = t_ctrl - t_obs
            row[I_WRITE] = t_write - t_ctrl
            row[I_LOG] = log_ns
            if track is not None:
                track(row)
            if fast and not k & 63 and ring.backlog >= capacity_margin:
                self._wait_for_writer(t_s)
            try:
                push(row)
            except LogError as err:
                code = safety.latch(FaultCode.LOG, t_s, f"log hand-off failed: {err}")
                if any(applied):
                    with suppress(LabError):
                        write(zero_cmd)
                    applied = zero_cmd
            t_end = perf()
            log_ns = t_end - t_write
            # --- statistics and live words ------------------------------------------------------
            lateness_arr[k] = lateness
            work_ns = t_end - (t_read if daq else t_wake)  # a DAQ read is mostly waiting: not work
            work_arr[k] = work_ns
            if lateness > max_lateness:
                max_lateness = lateness
            bucket = HIST + hist_index(buckets, lateness)
            words[bucket] += 1.0
            if not open_loop:
                for iq, iqd in R_ERR:
                    err_q = record[iq] - record[iqd]
                    sum_sq_err += err_q * err_q
                    if abs(err_q) > max_abs_err:
                        max_abs_err = abs(err_q)
            for i, v in enumerate(record[q_slice]):
                if v > max_q[i] or -v > max_q[i]:
                    max_q[i] = abs(v)
            v = applied[0]
            if v > max_cmd[0] or -v > max_cmd[0]:
                max_cmd[0] = abs(v)
            for j in range(1, n_in):
                v = abs(applied[j])
                if v > max_cmd[j]:
                    max_cmd[j] = v
            k += 1
            if not (fast and k & 15):  # fast runs outpace any viewer: publish every 16th tick
                words[LIVE_SEQ] += 1.0
                words[W_T_S] = t_s
                for w, i in live:
                    words[w] = row[i]
                words[LIVE_SEQ] += 1.0
                words[W_TICKS] = k
                words[W_LATE] = late_ticks
                words[W_LAT_LAST] = lateness
                words[W_WORK_LAST] = work_ns
            if code:
                self.state = RunState.ABORTED if code == FaultCode.ESTOP else RunState.FAILED
                self.stop_reason = FaultCode(code).label
                break
            if stopping and ramp_left <= 0:
                break
            deadline += period_ns
        self.ticks = k
        self.late_ticks = late_ticks
        self.daq_gap_ticks = gap_ticks
        self.sum_sq_err = sum_sq_err
        self.max_abs_err = max_abs_err
        words[Ctl.TICKS] = k
        words[Ctl.LATE_TICKS] = late_ticks
        words[Ctl.LATENESS_MAX_NS] = max_lateness
        if k:  # the last tick's values, whatever the publishing rate (under the seqlock, with its time)
            words[LIVE_SEQ] += 1.0
            words[W_T_S] = row[I_T] * 1e-9
            for w, i in live:
                words[w] = row[i]
            words[LIVE_SEQ] += 1.0

    def _wait_for_writer(self, t_s: float) -> None:
        """Fast mode only: the loop outruns the writer, so let it catch up (nothing is real-time)."""
        ring = self.ring
        consumed = ring.consumed
        stalled_since = time.monotonic()
        while ring.backlog >= ring.capacity // 2:
            if ring.writer_failed:
                return  # the push below raises and the run faults
            if ring.consumed != consumed:
                consumed = ring.consumed
                stalled_since = time.monotonic()
            elif time.monotonic() - stalled_since > 2.0:
                return  # the writer made no progress for 2 s: stalled or dead
            time.sleep(0.002)

    def summary(self) -> dict[str, Any]:
        n = self.ticks
        run = self.run_
        rig = self.rig
        lat = np.frombuffer(self.lateness, dtype=np.int64)[:n]
        work = np.frombuffer(self.work, dtype=np.int64)[:n]

        def pct(a: np.ndarray, p: float) -> float | None:
            return round(float(np.percentile(a, p)) / 1000.0, 3) if a.size else None

        closed = not run.kind.open_loop
        n_err = n * len(rig.tracking_axes)
        out: dict[str, Any] = {
            "run_id": run.run_id,
            "kind": run.kind.name,
            "rig": rig.name,
            "status": self.state.value,
            "stop_reason": self.stop_reason,
            "ticks": n,
            "rate_hz": run.rate_hz,
            "duration_s": n / run.rate_hz,
            "planned_duration_s": run.duration_s,
            "pacing": self.pacing.value,
            "tracking_axes": list(rig.tracking_axes),
        }
        # the tracking error in the tracked axes' unit: metres for the carts and the ball, radians for
        # angles (the cart's keys stay; they are None for a rig that tracks angles)
        linear = all(rig.axes[rig.axis_index(a)].kind.units[0] == "m" for a in rig.tracking_axes)
        unit = "m" if linear else "rad"
        out[f"rms_tracking_error_{unit}"] = math.sqrt(self.sum_sq_err / n_err) if closed and n_err else None
        out[f"max_abs_tracking_error_{unit}"] = self.max_abs_err if closed and n else None
        if not linear:
            out["rms_tracking_error_m"] = out["max_abs_tracking_error_m"] = None
        out.update(rig.summary_maxima(self.max_abs_q if n else None, self.max_abs_cmd))
        out.update(
            {
                "late_ticks": self.late_ticks,
            "daq_gap_ticks": self.daq_gap_ticks,
                "overrun_warnings": self.overrun_events,
                "lateness_p50_us": pct(lat, 50),
                "lateness_p99_us": pct(lat, 99),
                "lateness_p999_us": pct(lat, 99.9),
                "lateness_max_us": round(float(lat.max()) / 1000.0, 3) if n else None,
                "work_p50_us": pct(work, 50),
                "work_p99_us": pct(work, 99),
                "work_max_us": round(float(work.max()) / 1000.0, 3) if n else None,
                "faults": [self.safety.fault.as_dict()] if self.safety.fault else [],
            }
        )
        if self.tracker is not None:
            out.update(self.tracker.summary())
        supervisor = self.pipeline.supervisor
        if supervisor is not None:
            out.update(supervisor.summary())
        return out


def preflight(run: ResolvedRun, backend: Backend, pipeline: Any | None = None) -> tuple[Pacing, Any]:
    """What a run checks of itself and its backend before anything is armed (`labd config check` too):
    the rate the backend can pace, the pacing, the control pipeline, and the backend configured at the
    run's period. Returns the pacing and the pipeline."""
    cfg = run.config
    if run.rate_hz > backend.max_rate_hz * (1 + 1e-9):
        raise RunRefused(
            f"rate_hz: {run.rate_hz:g} Hz is above what backend {backend.name!r} can pace "
            f"({backend.max_rate_hz:g} Hz)"
        )
    if cfg.sim.exact_states and backend.name != "sim":
        raise RunRefused(
            f"sim.exact_states: only the simulator knows the plant's exact state; backend {backend.name!r} "
            "measures it (set sim.exact_states = false)"
        )
    pacing = choose_pacing(cfg.loop.pacing, backend.clock, run.spec.realtime, backend.name)
    from labd.assembly import build_pipeline, observer_start_refusal

    if pipeline is None:
        pipeline = build_pipeline(cfg)
    # a simulated run that starts moving where the observer starts at rest is refused, before arming
    refusal = None if backend.name != "sim" or run.kind.open_loop else observer_start_refusal(cfg, pipeline)
    if refusal is not None:
        raise RunRefused(refusal)
    backend.configure(period_s=run.period_s, on_blocks=run.spec.on_blocks)
    return pacing, pipeline


def execute_run(
    run: ResolvedRun,
    backend: Backend,
    ring: TickRing,
    control: LoopControl,
    *,
    pipeline: Any | None = None,
    on_armed: Callable[[dict[str, Any]], None] | None = None,
    signals: LoopSignals | None = None,
    owner_pid: int | None = None,
) -> LoopOutcome:
    """Run one resolved run on ``backend``, handing every tick to ``ring``; 0 V on every exit.

    Everything that can be refused is refused before the backend is armed: the pacing, the rate
    (above ``backend.max_rate_hz`` or shorter than the measured per-tick work), the controller config.
    ``on_armed`` is called once the backend is armed, just before the first tick. With ``owner_pid``
    (the parent of a loop process) the run faults when that process dies.
    """
    pacing, pipeline = preflight(run, backend, pipeline)
    want = ring.schema.control_slice.stop - ring.schema.control_slice.start
    if len(pipeline.record) != want:
        raise ConfigError(
            f"pipeline record has {len(pipeline.record)} fields, the {run.rig.name} schema {want}"
        )
    try:
        return _execute_prepared(run, backend, ring, control, pipeline, pacing, on_armed, signals, owner_pid)
    finally:
        pipeline.close()  # an isolated plugin's process ends with the run, whatever refused or ended it


def _execute_prepared(
    run: ResolvedRun,
    backend: Backend,
    ring: TickRing,
    control: LoopControl,
    pipeline: Any,
    pacing: Pacing,
    on_armed: Callable[[dict[str, Any]], None] | None,
    signals: LoopSignals | None,
    owner_pid: int | None,
) -> LoopOutcome:
    """execute_run from the measured work on: refusals, arming, the ticks, the outcome."""
    cfg = run.config
    measured_us: float | None = None
    if pacing is not Pacing.SIMULATED:
        pipeline.start()  # an isolated plugin's process, before its work is measured
        ctrl_ns, read_ns = measure_work_ns(pipeline, backend, open_loop=run.kind.open_loop)
        work_ns = ctrl_ns + read_ns
        measured_us = work_ns / 1000.0
        if work_ns > 0.9 * run.period_ns:
            raise RunRefused(
                f"rate_hz: {run.rate_hz:g} Hz is impossible here: the period ({run.period_ns / 1000:.0f} µs) "
                f"is shorter than the measured per-tick work (≈{work_ns / 1000:.0f} µs: controller "
                f"{ctrl_ns / 1000:.0f} µs, read {read_ns / 1000:.0f} µs); at most ≈"
                f"{0.9e9 / work_ns:.0f} Hz on this machine"
            )
        if read_ns:
            backend.configure(period_s=run.period_s, on_blocks=run.spec.on_blocks)  # back to t = 0
    if pacing is Pacing.SIMULATED and pipeline.supervisor is not None:
        pipeline.supervisor.simulated_clock()
    pipeline.start()
    pipeline.reset()
    own_signals = signals is None
    sig = signals if signals is not None else LoopSignals(control)
    loop = _RunLoop(run, backend, pipeline, ring, control, sig, pacing, owner_pid)
    words = control.words
    if words[Ctl.ESTOP]:
        raise RunRefused("an e-stop is latched: reset the rig first")
    cpu = loop_cpu(cfg.loop.cpu, pacing)
    tuning = tune_process(
        timer_slack_ns=cfg.loop.timer_slack_ns,
        cpu=cpu,
        sched_fifo=loop_sched_fifo(cfg.loop.sched_fifo, cpu, pacing),
        priority=cfg.loop.sched_priority,
    )
    gc_was_enabled = gc.isenabled()
    # collect and freeze now, before arming: a full collection can take tens of ms
    gc.collect()
    gc.freeze()
    gc.disable()
    ctx = sig.installed() if own_signals else _null_context(sig)
    with ctx:
        armed = False
        try:
            backend.arm()
            armed = True
            words[Ctl.ARMED] = 1.0
            words[Ctl.RUN_STATE] = RUN_STATES.index(RunState.RUNNING)
            ring.push_event(
                "run_start",
                {
                    "run_id": run.run_id,
                    "kind": run.kind.name,
                    "rate_hz": run.rate_hz,
                    "duration_s": run.duration_s,
                    "pacing": pacing.value,
                    "backend": backend.name,
                    "on_blocks": run.spec.on_blocks,
                    "tuning": tuning.as_dict(),
                    "measured_work_us": measured_us,
                    "label": run.spec.label,
                    **(
                        {"supervisor": pipeline.supervisor.certificate.describe()}
                        if pipeline.supervisor is not None
                        else {}
                    ),
                },
            )
            if on_armed is not None:
                on_armed(
                    {"pacing": pacing.value, "tuning": tuning.as_dict(), "measured_work_us": measured_us}
                )
            loop.run()
        except BaseException as err:  # an exception inside the loop: 0 V first, then report
            _zero(backend)
            if not armed:
                raise  # arming failed: nothing moved; the caller reports a refused run
            if isinstance(err, (KeyboardInterrupt, SystemExit, _Wake)):
                loop.state = RunState.ABORTED
                loop.stop_reason = type(err).__name__
            else:
                # the time of the last tick handed to the log: where the loop stopped
                t_s = ring.produced * run.period_s
                loop.safety.latch(FaultCode.INTERNAL, t_s, f"{type(err).__name__}: {err}")
                loop.state = RunState.FAILED
                loop.stop_reason = "internal error"
                if not isinstance(err, Exception):
                    raise
        finally:
            _zero(backend)
            # a backend whose port failed raises here too (its _disarm still ran): the run's fault
            # already says what failed, and the outcome must still be reported
            with suppress(Exception):
                backend.disarm()
            words[Ctl.ARMED] = 0.0
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            untune_process(tuning)
    with suppress(Exception):  # events are a courtesy; the outcome is not theirs to lose
        for kind, payload in backend.pop_events():
            ring.push_event(kind, payload)
    if pipeline.supervisor is not None:  # the switches since the last housekeeping tick
        with suppress(LogError):
            for kind, payload in pipeline.supervisor.pop_events():
                ring.push_event(kind, payload)
    fault = loop.safety.fault
    if fault is not None:
        words[Ctl.FAULT] = float(int(fault.code))
        with suppress(LogError):
            ring.push_event("fault", fault.as_dict())
    summary = loop.summary()
    with suppress(LogError):
        ring.push_event(
            "run_stop", {"status": loop.state.value, "reason": loop.stop_reason, "ticks": loop.ticks}
        )
    words[Ctl.RUN_STATE] = RUN_STATES.index(loop.state)
    return LoopOutcome(
        state=loop.state,
        ticks=loop.ticks,
        faults=[fault] if fault is not None else [],
        stop_reason=loop.stop_reason,
        summary=summary,
        pacing=pacing,
        measured_work_us=measured_us,
    )


@contextmanager
def _null_context(sig: LoopSignals) -> Iterator[LoopSignals]:
    yield sig


def _sim_values(values: tuple[float, ...] | None, n: int) -> tuple[float, ...]:
    """A sample's simulator fields, checked against the run's schema (a backend that reports none or
    the wrong number is a wiring error: the run stops with an internal fault, 0 V)."""
    if values is None or len(values) != n:
        raise RuntimeError(f"the backend reported simulator fields {values!r}, the run's schema has {n}")
    return values


def _zero(backend: Backend) -> None:
    """Write 0 V if the backend is armed; never raise (this runs on the way out of every path)."""
    try:
        if backend.armed:
            backend.write(backend.zero_command)
    except Exception:
        pass
