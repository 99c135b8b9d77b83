"""The rig's own long-lived process: it owns the backend, holds it disarmed at 0 V and runs the loop.

:class:`RigProcess` is the owner's handle (the daemon's run manager, ``labd run``, tests). The loop
process talks to it over a pipe for the rare things (run, reset, close) and through a few shared words
(:class:`labd.loop.LoopControl`) for the fast ones: e-stop and stop requests in, the live tick out. The
owner also runs each run's log writer process, so that when the loop process dies — even by kill -9 —
the owner notices at once (the process sentinel), writes 0 V through a fresh backend handle, marks the
run failed and has the writer finish the log with every tick that was handed over.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from labd.config import LabConfig
from labd.errors import (
    HardwareError,
    LabError,
    LabTimeoutError,
    LifecycleError,
    LogError,
    SafetyFault,
)
from labd.loop import Ctl, LoopControl, LoopSignals, execute_run
from labd.runs import RUN_KINDS, ResolvedRun, RunResult, RunSpec, RunState, resolve_run
from labd.safety import Fault, FaultCode
from logs.ring import TickRing, capacity_for
from logs.writer import WriterHandle, WriterResult, start_writer_process


class RigBusyError(LifecycleError):
    """A run is active, or a fault is latched: the request would move the rig and is refused."""


@dataclass(frozen=True)
class RigStatus:
    """A snapshot of the rig for ``GET /rig`` and ``labd status``."""

    backend: str
    lifecycle: str  # "stopped" | "starting" | "ready" | "running" | "dead" | "closed"
    armed: bool
    run_id: str | None
    run_state: RunState
    faults: list[dict[str, Any]]
    sample: dict[str, float] | None  # latest tick, SI units
    ticks: int
    lateness: dict[str, Any]
    pid: int | None
    alive: bool

    def as_dict(self) -> dict[str, Any]:
        return {
            "backend": self.backend,
            "lifecycle": self.lifecycle,
            "armed": self.armed,
            "run_id": self.run_id,
            "run_state": self.run_state.value,
            "faults": list(self.faults),
            "sample": self.sample,
            "ticks": self.ticks,
            "lateness": self.lateness,
            "pid": self.pid,
            "alive": self.alive,
        }


@dataclass
class _ActiveRun:
    resolved: ResolvedRun
    ring: TickRing
    writer: Any
    state: RunState = RunState.STARTING
    started_wall: float = field(default_factory=time.time)
    done: threading.Event = field(default_factory=threading.Event)
    result: RunResult | None = None


class RigProcess:
    """The loop's own process and its backend; one run at a time.

    ``on_death`` callbacks run (on the watcher thread) when the loop process dies unexpectedly.
    """

    def __init__(
        self,
        config: LabConfig,
        backend_name: str | None = None,
        *,
        on_death: Callable[[RigProcess], None] | None = None,
    ) -> None:
        self.config = config
        self.backend_name = backend_name or config.backend
        self._ctx = mp.get_context("spawn")
        self._control = LoopControl()
        self._proc: Any = None
        self._conn: Connection | None = None
        self._lock = threading.RLock()
        self._replies: list[tuple[Any, ...]] = []
        self._reply_cv = threading.Condition(self._lock)
        self._watcher: threading.Thread | None = None
        self._stop_watcher = threading.Event()
        self._active: _ActiveRun | None = None
        self._results: dict[str, RunResult] = {}
        self._runs: dict[str, _ActiveRun] = {}
        self._latched: list[Fault] = []
        self._lifecycle = "stopped"
        self._closing = False
        self._death_callbacks: list[Callable[[RigProcess], None]] = [on_death] if on_death else []
        self.backend_info: dict[str, Any] = {}
        self.death_detected_at: float | None = None

    # --- lifetime ----------------------------------------------------------------------------------
    def start(self, timeout: float = 60.0) -> RigProcess:
        """Spawn the loop process, open the backend there and hold it disarmed at 0 V."""
        with self._lock:
            if self.alive:
                return self
            self._closing = False
            parent, child = self._ctx.Pipe(duplex=True)
            self._control = LoopControl()
            self._proc = self._ctx.Process(
                target=rig_process_main,
                args=(child, self._control, self.config, self.backend_name),
                name=f"labd-loop-{self.backend_name}",
                daemon=True,
            )
            self._lifecycle = "starting"
            self._proc.start()
            child.close()
            self._conn = parent
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._kill()
                raise LabTimeoutError(
                    f"rig process did not open backend {self.backend_name!r} in {timeout} s"
                )
            ready = wait([parent, self._proc.sentinel], timeout=remaining)
            if parent in ready:
                try:
                    msg = parent.recv()
                except EOFError:
                    msg = ("open_failed", HardwareError("the rig process exited while starting"))
                if msg[0] == "ready":
                    self.backend_info = msg[1]
                    break
                if msg[0] == "open_failed":
                    self._kill()
                    self._lifecycle = "stopped"
                    err = msg[1]
                    raise err if isinstance(err, LabError) else HardwareError(str(err))
            elif self._proc.sentinel in ready:
                how = describe_exit(self._proc)
                self._kill()
                self._lifecycle = "stopped"
                raise HardwareError(f"the rig process exited while opening the backend ({how})")
        with self._lock:
            self._lifecycle = "ready"
            self._stop_watcher.clear()
            self._watcher = threading.Thread(target=self._watch, name="labd-rig-watcher", daemon=True)
            self._watcher.start()
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Stop any run (0 V), close the backend and end the loop process. Idempotent."""
        with self._lock:
            if self._lifecycle == "closed":
                return
            self._closing = True
            active = self._active
        if active is not None and self.alive:
            self._control.request(Ctl.STOP)
            active.done.wait(timeout)
        with self._lock:
            if self._conn is not None and self.alive:
                with contextlib.suppress(OSError, ValueError):
                    self._conn.send(("close",))
        if self._proc is not None:
            self._proc.join(timeout)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(2.0)
                if self._proc.is_alive():
                    self._proc.kill()
                    self._proc.join(2.0)
        self._stop_watcher.set()
        if self._watcher is not None and self._watcher is not threading.current_thread():
            self._watcher.join(timeout)
        with self._lock:
            active = self._active
        if active is not None:  # the process went before reporting: finish its log here
            self._finish_dead_run(active, "the rig was closed")
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            self._lifecycle = "closed"

    def __enter__(self) -> RigProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def add_death_callback(self, fn: Callable[[RigProcess], None]) -> None:
        self._death_callbacks.append(fn)

    # --- runs --------------------------------------------------------------------------------------
    def submit(self, spec: RunSpec, timeout: float = 30.0) -> str:
        """Validate and start a run; returns its id once the backend is armed.

        Raises :class:`RigBusyError` while a run is active or a fault is latched, a ConfigError
        (naming the field and limit) for a bad spec, LogError for an unwritable log path — all before
        anything moves.
        """
        with self._lock:
            self._check_can_run()
            resolved = resolve_run(self.config, spec)
            max_rate = float(self.backend_info.get("max_rate_hz", math.inf))
            if resolved.rate_hz > max_rate * (1 + 1e-9):
                from labd.loop import RunRefused

                raise RunRefused(
                    f"rate_hz: {resolved.rate_hz:g} Hz is above what backend {self.backend_name!r} "
                    f"can pace ({max_rate:g} Hz)"
                )
            if spec.on_blocks and not self.backend_info.get("supports_on_blocks", False):
                from labd.errors import ConfigError

                raise ConfigError(f"on_blocks: backend {self.backend_name!r} cannot do on-blocks runs")
            validate_controllers(resolved)
            ring, writer = open_run_log(resolved, backend_name=self.backend_name)
            active = _ActiveRun(resolved, ring, writer)
            self._active = active
            self._runs[resolved.run_id] = active
            self._control.clear_run_words()
            self._control[Ctl.RUN_STATE] = _state_index(RunState.STARTING)
            self._replies.clear()
            assert self._conn is not None
            self._conn.send(("run", resolved, ring.name))
            reply = self._await_reply(("accepted", "refused"), resolved.run_id, timeout)
            if reply[0] == "refused":
                self._active = None
                self._runs.pop(resolved.run_id, None)
                _discard_run_log(ring, writer, resolved.log_path)
                self._control[Ctl.RUN_STATE] = _state_index(RunState.IDLE)
                err = reply[2]
                raise err if isinstance(err, LabError) else HardwareError(str(err))
            active.state = RunState.RUNNING
            return resolved.run_id

    def stop_run(self, run_id: str | None = None, *, wait_s: float = 10.0) -> RunResult | None:
        """Ramp the command to 0 V over safety.stop_ramp_s, end the run, close its log.

        Returns the run's result (``None`` when no run is active or it did not end within ``wait_s``).
        """
        with self._lock:
            active = self._active
            if active is None or (run_id is not None and active.resolved.run_id != run_id):
                return None
            active.state = RunState.STOPPING
            self._control.request(Ctl.STOP)
        if wait_s > 0 and active.done.wait(wait_s):
            return active.result
        return None

    def estop(self, wait_s: float = 0.0) -> float | None:
        """E-stop: 0 V on the loop's next tick (the loop is woken at once), a latched fault.

        With ``wait_s`` > 0, waits until the loop has written 0 V and returns the latency in seconds
        from the request to that write (``None`` if it did not happen within ``wait_s``).
        """
        c = self._control
        c[Ctl.ESTOP_DONE_NS] = 0.0
        t_req = time.monotonic_ns()
        c[Ctl.ESTOP_REQUEST_NS] = float(t_req)
        c.request(Ctl.ESTOP)
        pid = self.pid
        if pid is not None and self.alive:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGUSR1)
        with self._lock:
            if not any(f.code is FaultCode.ESTOP for f in self._latched):
                self._latched.append(Fault(FaultCode.ESTOP, self._control[Ctl.T_S], "e-stop requested"))
        if wait_s <= 0:
            return None
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            done = c[Ctl.ESTOP_DONE_NS]
            if done:
                return max(0.0, (done - t_req) * 1e-9)
            if not self.alive:
                return None
            time.sleep(0.0002)
        return None

    def estop_done_ns(self) -> int:
        """CLOCK_MONOTONIC (ns) of the loop's 0 V write after the latest e-stop request (0: not yet)."""
        return int(self._control[Ctl.ESTOP_DONE_NS])

    def reset(self, timeout: float = 10.0) -> None:
        """Clear latched faults — only when no run is active, the rig is disarmed and the cart at rest."""
        with self._lock:
            if not self.alive:
                raise LifecycleError("reset: the rig process is not running (start it first)")
            if self._active is not None:
                raise RigBusyError(f"reset: run {self._active.resolved.run_id} is still active")
            self._replies.clear()
            assert self._conn is not None
            self._conn.send(("reset",))
            reply = self._await_reply(("reset_done", "reset_refused"), None, timeout)
            if reply[0] == "reset_refused":
                err = reply[2]
                raise err if isinstance(err, LabError) else SafetyFault(str(err))
            self._latched.clear()
            c = self._control
            c[Ctl.ESTOP] = 0.0
            c[Ctl.FAULT] = 0.0
            c[Ctl.ESTOP_DONE_NS] = 0.0
            c[Ctl.ATTENTION] = 0.0

    def wait(self, run_id: str, timeout: float | None = None) -> RunResult:
        """Block until run ``run_id`` has ended and its log is closed; its result."""
        with self._lock:
            run = self._runs.get(run_id)
            if run is None:
                if run_id in self._results:
                    return self._results[run_id]
                raise LifecycleError(f"unknown run {run_id!r}")
        if not run.done.wait(timeout):
            raise LabTimeoutError(f"run {run_id} did not end within {timeout} s")
        assert run.result is not None
        return run.result

    def result(self, run_id: str) -> RunResult | None:
        with self._lock:
            return self._results.get(run_id)

    def live(self) -> dict[str, Any]:
        """The latest tick: t_s, x_m, x_d_m, theta_rad, theta_d_rad, volts_applied (+ run_id, ticks)."""
        out: dict[str, Any] = dict(self._control.live())
        with self._lock:
            out["run_id"] = self._active.resolved.run_id if self._active else None
        out["ticks"] = int(self._control[Ctl.TICKS])
        return out

    def status(self) -> RigStatus:
        c = self._control
        with self._lock:
            active = self._active
            if active is not None:
                run_id: str | None = active.resolved.run_id
                run_state = active.state
            else:
                run_id = None
                run_state = RunState.IDLE
            faults = [f.as_dict() for f in self._latched]
            lifecycle = self._lifecycle
        if lifecycle == "ready" and active is not None:
            lifecycle = "running"
        live = c.live()
        ticks = int(c[Ctl.TICKS])
        sample = (
            {**live, "dx_hat_mps": c[Ctl.DX_HAT_MPS]} if ticks or self._results else None
        )
        hist = c.lateness_histogram()
        return RigStatus(
            backend=self.backend_name,
            lifecycle=lifecycle,
            armed=bool(c[Ctl.ARMED]) and self.alive,
            run_id=run_id,
            run_state=run_state,
            faults=faults,
            sample=sample,
            ticks=ticks,
            lateness={
                "last_us": c[Ctl.LATENESS_LAST_NS] / 1000.0,
                "max_us": c[Ctl.LATENESS_MAX_NS] / 1000.0,
                "late_ticks": int(c[Ctl.LATE_TICKS]),
                "p50_us": histogram_quantile(hist, 0.5),
                "p99_us": histogram_quantile(hist, 0.99),
                "histogram_us": hist,
            },
            pid=self.pid,
            alive=self.alive,
        )

    @property
    def latched_faults(self) -> list[Fault]:
        with self._lock:
            return list(self._latched)

    # --- internals -----------------------------------------------------------------------------------
    def _check_can_run(self) -> None:
        if not self.alive:
            raise LifecycleError("the rig process is not running (start it, or it died: see status())")
        if self._closing:
            raise LifecycleError("the rig is closing")
        if self._active is not None:
            raise RigBusyError(f"run {self._active.resolved.run_id} is active ({self._active.state.value})")
        if self._latched or self._control[Ctl.ESTOP]:
            names = ", ".join(f.code.label for f in self._latched) or "estop"
            raise RigBusyError(f"a fault is latched ({names}): reset the rig first")

    def _await_reply(self, kinds: tuple[str, ...], run_id: str | None, timeout: float) -> tuple[Any, ...]:
        deadline = time.monotonic() + timeout
        while True:
            for i, msg in enumerate(self._replies):
                if msg[0] in kinds and (run_id is None or msg[1] == run_id):
                    return self._replies.pop(i)
            if not self.alive and not self._replies:
                raise HardwareError("the rig process died")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LabTimeoutError(f"the rig process did not answer in {timeout} s")
            self._reply_cv.wait(min(remaining, 0.05))

    def _watch(self) -> None:
        conn = self._conn
        proc = self._proc
        assert conn is not None and proc is not None
        while not self._stop_watcher.is_set():
            try:
                ready = wait([conn, proc.sentinel], timeout=0.05)
            except OSError:
                break
            if conn in ready:
                try:
                    msg = conn.recv()
                except (EOFError, OSError):
                    msg = None
                if msg is not None:
                    self._handle(msg)
                    continue
            if proc.sentinel in ready or (conn in ready):
                # drain what the process said before it went
                with contextlib.suppress(EOFError, OSError):
                    while conn.poll(0):
                        self._handle(conn.recv())
                self._on_process_exit()
                break

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "finished":
            self._finish_run(msg[1], msg[2])
            return
        with self._lock:
            self._replies.append(msg)
            self._reply_cv.notify_all()

    def _finish_run(self, run_id: str, outcome: dict[str, Any]) -> None:
        with self._lock:
            active = self._runs.get(run_id)
        if active is None:
            return
        active.state = RunState.STOPPING  # the loop has stopped at 0 V; the log is being finished
        summary = dict(outcome["summary"])
        faults = [Fault(FaultCode(f["code"]), f["t_s"], f["message"]) for f in summary.get("faults", [])]
        state = RunState(outcome["state"])
        result = _close_run_log(active, summary, state)
        with self._lock:
            for f in faults:
                if not any(g.code is f.code for g in self._latched):
                    self._latched.append(f)
            self._settle(active, result)

    def _settle(self, active: _ActiveRun, result: RunResult) -> None:
        active.result = result
        active.state = result.state
        self._results[result.run_id] = result
        if self._active is active:
            self._active = None
        self._control[Ctl.RUN_STATE] = _state_index(result.state)
        active.done.set()

    def _on_process_exit(self) -> None:
        self.death_detected_at = time.monotonic()
        with self._lock:
            expected = self._closing
            active = self._active
            self._lifecycle = "closed" if expected else "dead"
            self._reply_cv.notify_all()
        if active is not None:
            self._finish_dead_run(active, f"the loop process died ({describe_exit(self._proc)})")
        if not expected:
            for fn in list(self._death_callbacks):
                with contextlib.suppress(Exception):
                    fn(self)

    def _finish_dead_run(self, active: _ActiveRun, why: str) -> None:
        if active.done.is_set():
            return
        fault = Fault(FaultCode.LOOP_DIED, self._control[Ctl.T_S], why)
        with self._lock:  # visible in status() at once; 0 V and the log follow
            self._latched.append(fault)
            active.state = RunState.FAILED
        zero_through_fresh_handle(self.config, self.backend_name)
        self._control[Ctl.ARMED] = 0.0
        ticks = active.ring.produced
        summary: dict[str, Any] = {
            "run_id": active.resolved.run_id,
            "kind": active.resolved.kind.name,
            "status": RunState.FAILED.value,
            "stop_reason": why,
            "ticks": ticks,
            "rate_hz": active.resolved.rate_hz,
            "duration_s": ticks / active.resolved.rate_hz,
            "planned_duration_s": active.resolved.duration_s,
            "rms_tracking_error_m": None,
            "max_abs_tracking_error_m": None,
            "max_abs_pendulum_rad": None,
            "max_abs_volts": None,
            "late_ticks": int(self._control[Ctl.LATE_TICKS]),
            "lateness_p50_us": None,
            "lateness_p99_us": None,
            "lateness_max_us": None,
            "work_p99_us": None,
            "faults": [fault.as_dict()],
        }
        result = _close_run_log(active, summary, RunState.FAILED)
        with self._lock:
            self._settle(active, result)

    def _kill(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)


def _state_index(state: RunState) -> float:
    return float(list(RunState).index(state))


def histogram_quantile(hist: list[tuple[float, int]], q: float) -> float | None:
    """The q-quantile (µs) of a bucketed histogram, interpolated within the bucket (as Prometheus)."""
    total = sum(c for _, c in hist)
    if total == 0:
        return None
    rank = q * total
    lo = 0.0
    seen = 0
    for bound, count in hist:
        if seen + count >= rank and count:
            if math.isinf(bound):
                return lo
            return lo + (bound - lo) * (rank - seen) / count
        seen += count
        lo = bound if not math.isinf(bound) else lo
    return lo


# --- logs: the writer runs beside the loop, owned by the rig's owner -----------------------------------


def validate_controllers(resolved: ResolvedRun) -> None:
    """Build the run's pipeline once in the owner: a bad controller config fails before anything starts."""
    if resolved.kind.open_loop:
        return
    from controllers.pipeline import ControlPipeline

    ControlPipeline.from_config(resolved.config)


def check_log_path(path: Path) -> None:
    """A clear LogError now, rather than a fault later, for a log path that cannot be written."""
    if path.exists() and path.is_dir():
        raise LogError(f"log path {path} is a directory")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise LogError(f"cannot create the log directory {parent}: {err}") from err
    if not os.access(parent, os.W_OK | os.X_OK):
        raise LogError(f"log directory {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise LogError(f"log file {path} exists and is not writable")


def run_metadata(resolved: ResolvedRun, backend_name: str) -> dict[str, Any]:
    spec = resolved.spec
    return {
        "run_id": resolved.run_id,
        "kind": resolved.kind.name,
        "backend": backend_name,
        "rate_hz": resolved.rate_hz,
        "duration_s": resolved.duration_s,
        "controller": None if resolved.kind.open_loop else resolved.config.controller.kind,
        "antistiction": resolved.config.antistiction.enabled,
        "on_blocks": spec.on_blocks,
        "overrides": list(spec.overrides),
        "label": spec.label,
        "profile": [list(s) for s in spec.profile.segments] if spec.profile is not None else None,
        **{f"user.{k}": v for k, v in spec.metadata.items()},
    }


def open_run_log(resolved: ResolvedRun, *, backend_name: str) -> tuple[TickRing, Any]:
    """The run's hand-off ring and its MCAP writer process (started before anything moves)."""
    check_log_path(resolved.log_path)
    ring = TickRing.create(capacity_for(resolved.rate_hz, resolved.config.loop.ring_seconds))
    try:
        writer = start_writer_process(
            resolved.log_path,
            ring.name,
            metadata={k: json.dumps(v) if not isinstance(v, str) else v
                      for k, v in run_metadata(resolved, backend_name).items()},
            config=resolved.config.to_toml_dict(),
            params=resolved.config.rig.plant.model_dump(mode="json"),
            expected_ticks=resolved.n_ticks,
        )
    except BaseException:
        ring.close()
        ring.unlink()
        raise
    return ring, writer


def _discard_run_log(ring: TickRing, writer: Any, path: Path) -> None:
    with contextlib.suppress(Exception):
        writer.abort()
    ring.close()
    ring.unlink()
    with contextlib.suppress(OSError):
        path.unlink()


def _close_run_log(active: _ActiveRun, summary: dict[str, Any], state: RunState) -> RunResult:
    """Finish the writer with the summary (it drains the ring first); the run's result."""
    resolved = active.resolved
    summary["log"] = str(resolved.log_path)
    summary["status"] = state.value
    ticks_logged: int | None = None
    try:
        ticks_logged = finish_writer(active.writer, active.ring, summary)
    except LabError as err:
        summary["log_error"] = str(err)
    summary["ticks_logged"] = ticks_logged
    active.ring.close()
    active.ring.unlink()
    return RunResult(resolved.run_id, state, resolved.log_path, summary)


def finish_writer(writer: WriterHandle, ring: TickRing, summary: dict[str, Any]) -> int:
    """Tell the writer the run is over; it writes the summary metadata and closes the file."""
    ring.mark_producer_done()
    if writer.alive:
        try:
            result: WriterResult = writer.finish(summary)
            return result.ticks_logged
        except (ValueError, OSError) as err:  # its pipe closed under us: it has gone
            if writer.alive:
                raise LogError(f"the log writer did not take the finish request: {err}") from err
        except LogError:
            if writer.alive:
                raise
    # the writer has exited: it finished the log itself (its producer died first) or it died
    try:
        collected: WriterResult = writer.collect(10.0, raise_on_error=False)
    except (ValueError, OSError) as err:
        raise LogError(
            f"the log writer died before finishing {writer.path}: run `labd logs recover` on it ({err})"
        ) from err
    summary["log_note"] = "the writer finished the log by itself"
    return collected.ticks_logged


def describe_exit(proc: Any) -> str:
    """``killed by SIGKILL`` or ``exit code 3`` for a process that has ended (reaped first: its sentinel
    can fire before ``exitcode`` is known, which read as "exit code None")."""
    code = proc.exitcode
    if code is None:
        with contextlib.suppress(Exception):
            proc.join(timeout=1.0)
        code = proc.exitcode
    if code is None:
        return "exit status unknown"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def zero_through_fresh_handle(config: LabConfig, backend_name: str) -> bool:
    """Write 0 V through a new backend handle (the loop process that held the rig is gone)."""
    from hw.registry import open_backend

    try:
        backend = open_backend(backend_name, config)
    except LabError:
        return False
    try:
        backend.configure(period_s=1.0 / config.loop.rate_hz)
        backend.arm()
        backend.write(0.0)
        return True
    except LabError:
        return False
    finally:
        with contextlib.suppress(Exception):
            backend.close()


# --- the loop process --------------------------------------------------------------------------------------


def rig_process_main(conn: Connection, control: LoopControl, config: LabConfig, backend_name: str) -> None:
    """Entry point of the loop process: open the backend, then serve run/reset/close requests."""
    from hw.registry import open_backend

    signals = LoopSignals(control)
    idle = {"flag": True}

    def on_sigusr1() -> None:  # e-stop while no run is armed: the output is already 0 V
        if not control[Ctl.ARMED]:
            control[Ctl.ESTOP_DONE_NS] = float(time.monotonic_ns())

    signals.on_idle_estop = on_sigusr1
    import controllers.pipeline  # noqa: F401 - imported now, so that the first run starts quickly

    backend = None
    with signals.installed():
        try:
            try:
                backend = open_backend(backend_name, config)
                backend.configure(period_s=1.0 / config.loop.rate_hz)
            except BaseException as err:  # report, then exit
                conn.send(("open_failed", _portable(err)))
                return
            conn.send(
                (
                    "ready",
                    {
                        "backend": backend_name,
                        "clock": backend.clock.value,
                        "max_rate_hz": backend.max_rate_hz,
                        "supports_on_blocks": backend.supports_on_blocks,
                        "pid": os.getpid(),
                    },
                )
            )
            backend_config = config
            owner_pid = os.getppid()
            while True:
                if signals.terminate:
                    return  # SIGTERM while idle (or during a run it ended): exit cleanly
                signals.signal_name = None  # a SIGINT only aborts the run it arrived in
                try:
                    msg = _recv_interruptible(conn, signals, owner_pid)
                except EOFError:
                    return  # the owner is gone
                if msg is None:
                    return
                if msg[0] == "close":
                    return
                if msg[0] == "run":
                    resolved, ring_name = msg[1], msg[2]
                    idle["flag"] = False
                    try:
                        if _backend_relevant(resolved.config) != _backend_relevant(backend_config):
                            backend.close()
                            backend = open_backend(backend_name, resolved.config)
                            backend_config = resolved.config
                        _serve_run(conn, control, backend, resolved, ring_name, signals, owner_pid)
                    finally:
                        idle["flag"] = True
                elif msg[0] == "reset":
                    try:
                        check_at_rest(backend, config)
                        conn.send(("reset_done", None, None))
                    except LabError as err:
                        conn.send(("reset_refused", None, _portable(err)))
        finally:
            if backend is not None:
                backend.close()
            control[Ctl.ARMED] = 0.0


def _recv_interruptible(conn: Connection, signals: LoopSignals, owner_pid: int) -> tuple[Any, ...] | None:
    while True:
        if signals.terminate or os.getppid() != owner_pid:
            return None
        if conn.poll(0.1):
            msg: tuple[Any, ...] = conn.recv()
            return msg


def _backend_relevant(config: LabConfig) -> Any:
    return (config.backend, config.sim.model_dump(), config.rig.encoders.model_dump())


def _serve_run(
    conn: Connection,
    control: LoopControl,
    backend: Any,
    resolved: ResolvedRun,
    ring_name: str,
    signals: LoopSignals,
    owner_pid: int,
) -> None:
    try:
        # the owner stays the registered producer, so the writer waits for its summary if we die
        ring = TickRing.attach(ring_name, push_for_registered_producer=True)
    except LabError as err:
        conn.send(("refused", resolved.run_id, _portable(err)))
        return
    accepted = {"sent": False}

    def on_armed(info: dict[str, Any]) -> None:
        accepted["sent"] = True
        conn.send(("accepted", resolved.run_id, info))

    try:
        try:
            outcome = execute_run(
                resolved, backend, ring, control, on_armed=on_armed, signals=signals, owner_pid=owner_pid
            )
        except Exception as err:  # refused before arming (rate, pacing, controller config)
            if not accepted["sent"]:
                conn.send(("refused", resolved.run_id, _portable(err)))
                return
            raise
        conn.send(
            (
                "finished",
                resolved.run_id,
                {"state": outcome.state.value, "summary": outcome.summary, "ticks": outcome.ticks},
            )
        )
    finally:
        ring.close()


def check_at_rest(backend: Any, config: LabConfig, window_s: float = 0.1) -> None:
    """Raise SafetyFault unless the backend is disarmed and the cart is not moving."""
    from hw.base import Clock
    from hw.encoders import EncoderScale

    if backend.armed:
        raise SafetyFault("reset: the rig is still armed")
    enc = EncoderScale.from_config(config.rig.encoders)
    limit = config.safety.rest_velocity_mps
    if backend.clock is Clock.SIMULATED:
        # simulated time only passes when read: let the cart settle for up to 5 s of simulated time
        n_window = max(2, round(window_s / backend.period_s))
        xs: list[tuple[int, float]] = []
        max_reads = round(5.0 / backend.period_s)
        for _ in range(max_reads):
            s = backend.read()
            xs.append((s.t_ns, enc.cart_position_m(s.cart_counts)))
            if len(xs) > n_window:
                xs.pop(0)
                v = (xs[-1][1] - xs[0][1]) / ((xs[-1][0] - xs[0][0]) * 1e-9)
                if abs(v) < limit:
                    return
        raise SafetyFault(f"reset refused: the cart is moving ({v:+.3f} m/s ≥ {limit:g} m/s)")
    first = backend.read()
    t_end = time.monotonic() + window_s
    last = first
    while time.monotonic() < t_end:
        last = backend.read()
        if backend.clock is Clock.HOST:
            time.sleep(backend.period_s)
    dt = (last.t_ns - first.t_ns) * 1e-9
    if dt <= 0:
        raise SafetyFault("reset refused: no fresh samples from the rig (stale data)")
    v = (enc.cart_position_m(last.cart_counts) - enc.cart_position_m(first.cart_counts)) / dt
    if abs(v) >= limit:
        raise SafetyFault(
            f"reset refused: the cart is moving ({v:+.3f} m/s ≥ {limit:g} m/s); wait until it rests"
        )


def _portable(err: BaseException) -> BaseException:
    """An exception that survives pickling to the owner (LabError subclasses take one message)."""
    import pickle

    if isinstance(err, LabError):
        try:
            pickle.loads(pickle.dumps(err))
            return err
        except Exception:
            return LabError(f"{type(err).__name__}: {err}")
    return HardwareError(f"{type(err).__name__}: {err}")


__all__ = [
    "RUN_KINDS",
    "RigBusyError",
    "RigProcess",
    "RigStatus",
    "histogram_quantile",
    "run_in_process",
]


# --- one run in the calling process --------------------------------------------------------------------


def run_in_process(
    config: LabConfig,
    spec: RunSpec,
    backend_name: str | None = None,
    *,
    backend: Any | None = None,
    control: LoopControl | None = None,
    on_armed: Callable[[dict[str, Any]], None] | None = None,
) -> RunResult:
    """Run one run in this process (its own writer process still writes the log); 0 V on every exit.

    ``labd run trajectory --fast`` uses this: a simulated-clock run needs no isolation from an API, and
    skipping the loop process saves its start-up. ``backend`` may be a ready instance (tests).
    """
    from hw.registry import open_backend

    name = backend_name or config.backend
    resolved = resolve_run(config, spec)
    validate_controllers(resolved)
    own_backend = backend is None
    bk = open_backend(name, resolved.config) if backend is None else backend
    try:
        ring, writer = open_run_log(resolved, backend_name=getattr(bk, "name", name))
        active = _ActiveRun(resolved, ring, writer)
        ctl = control if control is not None else LoopControl()
        try:
            outcome = execute_run(resolved, bk, ring, ctl, on_armed=on_armed)
        except BaseException:
            _discard_run_log(ring, writer, resolved.log_path)
            raise
        return _close_run_log(active, dict(outcome.summary), outcome.state)
    finally:
        if own_backend:
            bk.close()
