"""One run's loop, from the checks before arming to the outcome: the only caller of the backend and
the controllers during a run.

Each tick: wait for the tick (the run's pacer: host deadline, DAQ sample, or not at all on a simulated
clock) → read the sample → :meth:`ControlPipeline.observe` (counts → x, θ → observer) → desired
trajectory and law (:meth:`ControlPipeline.control`, or the open-loop
:class:`~labd.runs.VoltageProfile`) → safety (the owner's requests, the checks due, the stop ramp,
:class:`~labd.safety.SafetyMonitor`'s limits, clamp and slew) → write volts → hand the tick record to
the log ring, count the tick's statistics, publish the live words. The state machines beside the tick
are small objects bound once per run: ``pacers``, ``requests``, ``stopramp``, ``housekeeping``,
``stats``, ``tickrow`` and ``control.LiveWriter``. Every exit path — the end of the run, a fault, a
stop request, an exception, SIGTERM or SIGINT — leaves 0 V written (``try/finally`` around the ticks,
then ``backend.disarm()``).

:func:`execute_run` runs one resolved run in the calling process; :mod:`labd.loopproc` calls it inside
the rig's own process, ``labd run trajectory --fast`` may call it in the command's own process."""

from __future__ import annotations

import gc
import math
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any

import numpy as np

from hw.base import Backend, Clock
from labd.core.errors import ConfigError, ControllerFault, LabError, LogError
from labd.loop.control import RUN_STATES, Ctl, LiveWriter, LoopControl
from labd.loop.housekeeping import Housekeeping
from labd.loop.pacers import pacer_for
from labd.loop.pacing import Pacing, choose_pacing, loop_cpu, loop_sched_fifo, tune_process, untune_process
from labd.loop.requests import OwnerRequests, Verdict
from labd.loop.signals import LoopSignals, _Wake
from labd.loop.stats import TickStats
from labd.loop.stopramp import StopRamp
from labd.loop.tickrow import TickRow, _sim_values
from labd.runs import ResolvedRun, RunState
from labd.safety import Fault, FaultCode, SafetyMonitor, guards_for
from logs.ring import TickRing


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
    """One run's ticks: the state machines are bound once here, :meth:`run` is the tick."""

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
        self.run_ = run
        self.backend = backend
        self.pipeline = pipeline
        self.ring = ring
        self.control = control
        self.pacing = pacing
        cfg = run.config
        rig = self.rig = run.rig
        schema = ring.schema
        layout = pipeline.layout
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
        self.ticks = 0
        self.verdict = Verdict()
        self.signals = signals
        self.ramp = StopRamp(self.safety, max(1, round(cfg.safety.stop_ramp_s * run.rate_hz)), rig.m)
        self.requests = OwnerRequests(control.words, self.safety, signals, self.ramp, self.verdict)
        self.housekeeping = Housekeeping(
            run.rate_hz, self.safety, ring, backend, pipeline.supervisor, owner_pid
        )
        errors = [
            (layout.position[i], layout.desired[i]) for i in (rig.axis_index(a) for a in rig.tracking_axes)
        ]
        self.stats = TickStats(
            run.n_ticks,
            control.words,
            self.safety,
            ring,
            record=pipeline.record,
            errors=[] if run.kind.open_loop else errors,
            n_axes=rig.n,
            n_inputs=rig.m,
            half_period_ns=run.period_ns // 2,
            max_late=cfg.loop.max_consecutive_late,
            overrun_fault=cfg.loop.overrun_policy == "fault",
        )
        self.row = TickRow(schema, layout, open_loop=run.kind.open_loop)
        self.live = LiveWriter(control, schema)
        self.tracker = None if run.kind.open_loop else rig.run_tracker(schema)
        self.pacer = pacer_for(
            pacing, period_ns=run.period_ns, spin_ns=int(cfg.loop.spin_us * 1000), signals=signals, ring=ring
        )

    @property
    def state(self) -> RunState:
        return self.verdict.state

    @property
    def stop_reason(self) -> str:
        return self.verdict.reason

    def run(self) -> None:
        """The ticks: read → observe → control → safety → write → record, until the run's last tick, a
        fault or a stop. The pacer, the owner's requests, the stop ramp, the housekeeping, the statistics
        and the live words are bound once, here; everything touched per tick is a local (a method or a
        closure per phase cost 0.5 to 1.2 µs a tick at the median, 5 to 14 % at the 5 kHz p99; writing
        the row one slice per part is no slower than field by field: ``python -m bench baseline``)."""
        run, pipeline, safety, stats, pacer = self.run_, self.pipeline, self.safety, self.stats, self.pacer
        read, write, push = self.backend.read, self.backend.write, self.ring.push
        observe, observe_state = pipeline.observe, pipeline.observe_state
        command = _commands(run, pipeline, safety)
        check_sample, check_state, latch = safety.check_sample, safety.check_state, safety.latch
        limit, serve, housekeeping = safety.limit, self.requests.serve, self.housekeeping.run
        wait, pace, keep_up, work_from_read = pacer.wait, pacer.lateness, pacer.keep_up, pacer.work_from_read
        late = stats.late
        ramp, ramp_step, publish = self.ramp, self.ramp.step, self.live.publish
        track = self.tracker.add if self.tracker is not None else None
        perf, words, record, row = time.perf_counter_ns, self.control.words, pipeline.record, self.row.row
        n_ticks, last_tick, n_axes = run.n_ticks, run.n_ticks - 1, run.rig.n
        q_slice, dq_slice = slice(0, n_axes), slice(n_axes + 1, 3 * n_axes, 2)  # controllers.base layout
        half_period_ns = run.period_ns // 2
        live_mask = 15 if self.pacing is Pacing.SIMULATED else 0  # fast runs outpace any viewer
        ATT, ESTOP, ESTOP_DONE = int(Ctl.ATTENTION), int(Ctl.ESTOP), int(Ctl.ESTOP_DONE_NS)
        zero_cmd = applied = [0.0] * run.rig.m
        t0_sample, log_ns, due, stopping, k = 0, 0, 0, False, 0
        head, control, n_sim, sim_at, cmd_at, applied_at, tail = self.row.parts
        done = _after_tick(stats.tally, publish, stats.progress, live_mask)
        pacer.start()
        while k < n_ticks:
            # --- read -------------------------------------------------------------------------------
            t_wake = wait()
            try:
                sample = read()
            except Exception as err:  # whatever the backend raises (a LabError, an OSError of its port …)
                row, k = self._read_failed(err, after_a_tick=k > 0), k + 1
                break
            t_read = perf()
            t0_sample = t0_sample if k else sample.t_ns
            t_ns = sample.t_ns - t0_sample
            t_s = t_ns * 1e-9
            lateness = pace(t_wake, t_read, sample.t_ns, t_s)
            code = check_sample(sample.seq, sample.t_ns, status := int(sample.status), t_s)
            if lateness > half_period_ns:
                code = late(k, lateness, t_s, code)
            # --- observe ----------------------------------------------------------------------------
            if sample.state is None:
                observe(sample.counts, applied)
            else:  # a simulator in exact-state mode: the law sees the plant's true state
                observe_state(sample.state[:n_axes], sample.state[n_axes:])
            if not code:
                code = check_state(record[q_slice], record[dq_slice], t_s)
            t_obs = perf()
            # --- control, then safety: the owner's requests, the checks due, the stop ramp, the limits
            cmd = command(t_s, code)
            code = safety.code  # a ControllerFault latched
            if words[ATT]:
                code = serve(t_s, code, applied)
                stopping = ramp.active
            if k >= due and not code:
                due, code = housekeeping(k, t_s)
            ramping = stopping and not code
            applied = ramp_step(cmd, t_s) if ramping else limit(cmd, t_s)
            if k == last_tick and not ramping:
                applied = safety.zero()  # the run's last command is 0 V, and the log shows it
            code = safety.code
            t_ctrl = perf()
            # --- write ------------------------------------------------------------------------------
            try:
                write(applied)
            except Exception as err:  # whatever the backend raises: a hardware fault, never "internal"
                code, applied = latch(FaultCode.HARDWARE, t_s, f"write failed: {err}"), zero_cmd
            t_write = perf()
            if code and words[ESTOP] and not words[ESTOP_DONE]:
                words[ESTOP_DONE] = float(time.monotonic_ns())
            # --- record: the row in schema order (tickrow.TickRow), then the log's ring -------------
            row[head] = (t_ns, sample.seq, *sample.counts, status)
            row[control] = record
            if n_sim:
                row[sim_at] = _sim_values(sample.sim, n_sim)
            row[cmd_at], row[applied_at] = cmd, applied
            row[tail] = (safety.saturated, code, lateness, t_read - t_wake, t_obs - t_read, t_ctrl - t_obs,
                         t_write - t_ctrl, log_ns)  # fmt: skip
            if track is not None:
                track(row)
            if not k & 63:
                keep_up(t_s)
            try:
                push(row)
            except LogError as err:
                code, applied = self._hand_off_failed(err, t_s, applied)
            t_end = perf()
            log_ns = t_end - t_write
            done(k, lateness, t_end - (t_read if work_from_read else t_wake), applied, t_s, row)
            k += 1
            if code or (stopping and ramp.done):
                break
        if safety.code:
            self.verdict.fault(safety.code)
        self.ticks = k
        self.stats.finish(k)
        if k:  # the last tick's values, whatever the publishing rate
            publish(row[self.row.i_t] * 1e-9, row)

    def _read_failed(self, err: Exception, *, after_a_tick: bool) -> list[float | int]:
        """A failed read ends the run: the fault goes on a tick of its own, one period after the last
        (or at 0), with 0 on every input."""
        t_s = self.row.row[self.row.i_t] * 1e-9 + self.run_.period_s if after_a_tick else 0.0
        code = self.safety.latch(FaultCode.HARDWARE, t_s, f"read failed: {err}")
        _zero(self.backend)
        row = self.row.read_failed(round(t_s * 1e9) if after_a_tick else None, code)
        with suppress(LogError):
            self.ring.push(row)
        self.verdict.state = RunState.FAILED
        self.verdict.reason = FaultCode.HARDWARE.label
        return row

    def _hand_off_failed(self, err: LogError, t_s: float, applied: list[float]) -> tuple[int, list[float]]:
        """The ring refused the tick: a log fault, and 0 V at once if anything was driven."""
        code = self.safety.latch(FaultCode.LOG, t_s, f"log hand-off failed: {err}")
        if any(applied):
            applied = [0.0] * len(applied)
            with suppress(LabError):
                self.backend.write(applied)
        return code, applied

    def summary(self) -> dict[str, Any]:
        n = self.ticks
        run = self.run_
        rig = self.rig
        stats = self.stats
        lat = np.frombuffer(stats.lateness, dtype=np.int64)[:n]
        work = np.frombuffer(stats.work, dtype=np.int64)[:n]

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
        out[f"rms_tracking_error_{unit}"] = math.sqrt(stats.sum_sq_err / n_err) if closed and n_err else None
        out[f"max_abs_tracking_error_{unit}"] = stats.max_abs_err if closed and n else None
        if not linear:
            out["rms_tracking_error_m"] = out["max_abs_tracking_error_m"] = None
        out.update(rig.summary_maxima(stats.max_abs_q if n else None, stats.max_abs_cmd))
        out.update(
            {
                "late_ticks": stats.late_ticks,
                "daq_gap_ticks": self.pacer.gap_ticks,
                "overrun_warnings": stats.overrun_events,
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


def _after_tick(
    tally: Callable[[int, int, int, list[float]], None],
    publish: Callable[[float, list[float | int]], None],
    progress: Callable[[int, int, int], None],
    live_mask: int,
) -> Callable[[int, int, int, list[float], float, list[float | int]], None]:
    """``done(k, lateness, work_ns, applied, t_s, row)``: after tick ``k`` is handed to the log (outside
    its measured work), its statistics, and the live words every ``live_mask + 1`` ticks."""

    def done(
        k: int, lateness: int, work_ns: int, applied: list[float], t_s: float, row: list[float | int]
    ) -> None:
        tally(k, lateness, work_ns, applied)
        if not (k + 1) & live_mask:
            publish(t_s, row)
            progress(k + 1, lateness, work_ns)

    return done


def _commands(run: ResolvedRun, pipeline: Any, safety: SafetyMonitor) -> Callable[[float, int], list[float]]:
    """The tick's commands at t_s, given its fault code so far: an open-loop run's profile on the first
    input (0 on the others, fault or not: the limits make it 0 V); the law, 0 on a faulted tick, and a
    ``ControllerFault`` latched (singularity, runaway) with 0 on every input."""
    zero = [0.0] * run.rig.m
    if run.kind.open_loop:
        profile = run.spec.profile
        volts_at = profile.volts_at if profile is not None else lambda t_s: 0.0
        record, law_at = pipeline.record, pipeline.layout.law  # the profile is the law, no feed-forward

        def open_loop(t_s: float, code: int) -> list[float]:
            cmd = [volts_at(t_s), *zero[1:]]
            for i, v in zip(law_at, cmd, strict=True):
                record[i] = v
            return cmd

        return open_loop
    law, latch = pipeline.control, safety.latch

    def closed_loop(t_s: float, code: int) -> list[float]:
        if code:
            return zero
        try:
            return law(t_s)
        except ControllerFault as err:
            latch(FaultCode.CONTROLLER, t_s, f"controller fault: {err}")
            return zero

    return closed_loop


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
    from labd.assembly import build_pipeline, certificate_start_refusal, observer_start_refusal

    if pipeline is None:
        pipeline = build_pipeline(cfg)
    # a simulated run that starts moving where the observer starts at rest, or outside the supervisor's
    # certificate, is refused, before arming
    refusal = (
        None
        if backend.name != "sim" or run.kind.open_loop
        else (observer_start_refusal(cfg, pipeline) or certificate_start_refusal(cfg, pipeline))
    )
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
        spins_whole_period=pacing is Pacing.HOST and cfg.loop.spin_us * 1000 >= run.period_ns,
    )
    if pacing is not Pacing.SIMULATED:
        pipeline.follow_loop()  # an isolated plugin's process beside the tuned loop, warmed, before arming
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
                loop.verdict.state = RunState.ABORTED
                loop.verdict.reason = type(err).__name__
            else:
                # the time of the last tick handed to the log: where the loop stopped
                t_s = ring.produced * run.period_s
                loop.safety.latch(FaultCode.INTERNAL, t_s, f"{type(err).__name__}: {err}")
                loop.verdict.state = RunState.FAILED
                loop.verdict.reason = "internal error"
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


def _zero(backend: Backend) -> None:
    """Write 0 V if the backend is armed; never raise (this runs on the way out of every path)."""
    try:
        if backend.armed:
            backend.write(backend.zero_command)
    except Exception:
        pass
