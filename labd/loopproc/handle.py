"""The owner's handle on the loop's own long-lived process: :class:`LoopProcess`.

The loop process owns the backend, holds it disarmed at 0 V and runs the loop
(:mod:`labd.loopproc.server`). Its owner — the daemon's run manager, ``labd run``, tests — holds a
:class:`LoopProcess` and talks to it over a pipe for the rare things (run, reset, close; the records of
:mod:`labd.loopproc.messages`) and through a few shared words (:class:`labd.loop.LoopControl`) for the
fast ones: e-stop and stop requests in, the live tick out. The owner also runs each run's log writer
process (:mod:`labd.loopproc.runlog`), so that when the loop process dies — even by kill -9 — the owner
notices at once (the process sentinel), writes 0 V through a fresh backend handle, marks the run failed
and has the writer finish the log with every tick that was handed over.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection, wait
from typing import Any

from labd.assembly import live_fields_for
from labd.config import LabConfig
from labd.core.errors import (
    HardwareError,
    LabError,
    LabTimeoutError,
    LifecycleError,
    SafetyFault,
)
from labd.loop import Ctl, LoopControl
from labd.loopproc import messages as msg
from labd.loopproc.runlog import ActiveRun, close_run_log, discard_run_log, open_run_log, validate_controllers
from labd.loopproc.server import loop_process_main
from labd.loopproc.status import LoopStatus, histogram_quantile
from labd.runs import RunResult, RunSpec, RunState, resolve_run
from labd.safety import Fault, FaultCode


class LoopBusyError(LifecycleError):
    """A run is active, or a fault is latched: the request would move the rig and is refused."""


class LoopProcess:
    """The loop's own process and its backend; one run at a time.

    ``on_death`` callbacks run (on the watcher thread) when the loop process dies unexpectedly.
    """

    def __init__(
        self,
        config: LabConfig,
        backend_name: str | None = None,
        *,
        on_death: Callable[[LoopProcess], None] | None = None,
    ) -> None:
        self.config = config
        self.backend_name = backend_name or config.backend
        self._ctx = mp.get_context("spawn")
        self._control = LoopControl(live_fields=live_fields_for(config))
        self._proc: Any = None
        self._conn: Connection | None = None
        self._lock = threading.RLock()
        self._replies: list[msg.Reply] = []
        self._reply_cv = threading.Condition(self._lock)
        self._watcher: threading.Thread | None = None
        self._stop_watcher = threading.Event()
        self._active: ActiveRun | None = None
        self._results: dict[str, RunResult] = {}
        self._runs: dict[str, ActiveRun] = {}
        self._latched: list[Fault] = []
        self._lifecycle = "stopped"
        self._closing = False
        self._death_callbacks: list[Callable[[LoopProcess], None]] = [on_death] if on_death else []
        self.backend_info: dict[str, Any] = {}
        self.death_detected_at: float | None = None

    # --- lifetime ----------------------------------------------------------------------------------
    def start(self, timeout: float = 60.0) -> LoopProcess:
        """Spawn the loop process, open the backend there and hold it disarmed at 0 V."""
        with self._lock:
            if self.alive:
                return self
            self._closing = False
            parent, child = self._ctx.Pipe(duplex=True)
            self._control = LoopControl(live_fields=self._control.live_fields)
            self._proc = self._ctx.Process(
                target=loop_process_main,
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
                    f"loop process did not open backend {self.backend_name!r} in {timeout} s"
                )
            ready = wait([parent, self._proc.sentinel], timeout=remaining)
            if parent in ready:
                try:
                    hello: msg.FromLoop = parent.recv()
                except EOFError:
                    hello = msg.OpenFailed(HardwareError("the loop process exited while starting"))
                if isinstance(hello, msg.Ready):
                    self.backend_info = hello.info
                    break
                if isinstance(hello, msg.OpenFailed):
                    self._kill()
                    self._lifecycle = "stopped"
                    err = hello.error
                    raise err if isinstance(err, LabError) else HardwareError(str(err))
            elif self._proc.sentinel in ready:
                how = describe_exit(self._proc)
                self._kill()
                self._lifecycle = "stopped"
                raise HardwareError(f"the loop process exited while opening the backend ({how})")
        with self._lock:
            self._lifecycle = "ready"
            self._stop_watcher.clear()
            self._watcher = threading.Thread(target=self._watch, name="labd-loop-watcher", daemon=True)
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
                    self._conn.send(msg.Close())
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
            self._finish_dead_run(active, "the loop process was closed")
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            self._lifecycle = "closed"

    def __enter__(self) -> LoopProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def active_ring(self) -> tuple[str, str] | None:
        """(run id, tick-ring name) of the active run, for observers that map the ring read-only."""
        active = self._active  # one attribute read: never waits for the lock a submit may hold
        return (active.resolved.run_id, active.ring.name) if active is not None else None

    @property
    def live_fields(self) -> tuple[str, ...]:
        """The tick fields the live words carry (the rig's positions, desired, rates, commands)."""
        return self._control.live_fields

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def add_death_callback(self, fn: Callable[[LoopProcess], None]) -> None:
        self._death_callbacks.append(fn)

    # --- runs --------------------------------------------------------------------------------------
    def submit(self, spec: RunSpec, timeout: float = 30.0) -> str:
        """Validate and start a run; returns its id once the backend is armed.

        Raises :class:`LoopBusyError` while a run is active or a fault is latched, a ConfigError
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
                from labd.core.errors import ConfigError

                raise ConfigError(f"on_blocks: backend {self.backend_name!r} cannot do on-blocks runs")
            design = validate_controllers(resolved)
            ring, writer = open_run_log(resolved, backend_name=self.backend_name, design=design)
            active = ActiveRun(resolved, ring, writer)
            self._active = active
            self._runs[resolved.run_id] = active
            self._control.clear_run_words()
            self._control[Ctl.RUN_STATE] = _state_index(RunState.STARTING)
            self._replies.clear()
            assert self._conn is not None
            self._conn.send(msg.StartRun(resolved, ring.name))
            reply = self._await_reply((msg.Accepted, msg.Refused), resolved.run_id, timeout)
            if isinstance(reply, msg.Refused):
                self._active = None
                self._runs.pop(resolved.run_id, None)
                discard_run_log(ring, writer, resolved.log_path)
                self._control[Ctl.RUN_STATE] = _state_index(RunState.IDLE)
                err = reply.error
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
                raise LifecycleError("reset: the loop process is not running (start it first)")
            if self._active is not None:
                raise LoopBusyError(f"reset: run {self._active.resolved.run_id} is still active")
            self._replies.clear()
            assert self._conn is not None
            self._conn.send(msg.Reset())
            reply = self._await_reply((msg.ResetDone, msg.ResetRefused), None, timeout)
            if isinstance(reply, msg.ResetRefused):
                err = reply.error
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

    def status(self) -> LoopStatus:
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
        sample = live if ticks or self._results else None
        hist = c.lateness_histogram()
        return LoopStatus(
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
            raise LifecycleError("the loop process is not running (start it, or it died: see status())")
        if self._closing:
            raise LifecycleError("the loop process is closing")
        if self._active is not None:
            raise LoopBusyError(f"run {self._active.resolved.run_id} is active ({self._active.state.value})")
        if self._latched or self._control[Ctl.ESTOP]:
            names = ", ".join(f.code.label for f in self._latched) or "estop"
            raise LoopBusyError(f"a fault is latched ({names}): reset the rig first")

    def _await_reply(self, kinds: tuple[type, ...], run_id: str | None, timeout: float) -> msg.Reply:
        deadline = time.monotonic() + timeout
        while True:
            for i, reply in enumerate(self._replies):
                if isinstance(reply, kinds) and (run_id is None or getattr(reply, "run_id", None) == run_id):
                    return self._replies.pop(i)
            if not self.alive and not self._replies:
                raise HardwareError("the loop process died")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LabTimeoutError(f"the loop process did not answer in {timeout} s")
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
                    said: msg.FromLoop | None = conn.recv()
                except (EOFError, OSError):
                    said = None
                if said is not None:
                    self._handle(said)
                    continue
            if proc.sentinel in ready or (conn in ready):
                # drain what the process said before it went
                with contextlib.suppress(EOFError, OSError):
                    while conn.poll(0):
                        self._handle(conn.recv())
                self._on_process_exit()
                break

    def _handle(self, said: msg.FromLoop) -> None:
        if isinstance(said, msg.Finished):
            self._finish_run(said)
            return
        if isinstance(said, msg.Accepted | msg.Refused | msg.ResetDone | msg.ResetRefused):
            with self._lock:
                self._replies.append(said)
                self._reply_cv.notify_all()

    def _finish_run(self, finished: msg.Finished) -> None:
        with self._lock:
            active = self._runs.get(finished.run_id)
        if active is None:
            return
        active.state = RunState.STOPPING  # the loop has stopped at 0 V; the log is being finished
        summary = dict(finished.summary)
        faults = [Fault(FaultCode(f["code"]), f["t_s"], f["message"]) for f in summary.get("faults", [])]
        state = RunState(finished.state)
        result = close_run_log(active, summary, state)
        with self._lock:
            for f in faults:
                if not any(g.code is f.code for g in self._latched):
                    self._latched.append(f)
            self._settle(active, result)

    def _settle(self, active: ActiveRun, result: RunResult) -> None:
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

    def _finish_dead_run(self, active: ActiveRun, why: str) -> None:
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
        result = close_run_log(active, summary, RunState.FAILED)
        with self._lock:
            self._settle(active, result)

    def _kill(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)


def _state_index(state: RunState) -> float:
    return float(list(RunState).index(state))


def zero_through_fresh_handle(config: LabConfig, backend_name: str) -> bool:
    """Write 0 V through a new backend handle (the loop process that held the rig is gone)."""
    from hw.registry import open_backend
    from labd.config import backend_setup

    try:
        backend = open_backend(backend_name, backend_setup(config))
    except LabError:
        return False
    try:
        backend.configure(period_s=1.0 / config.loop.rate_hz)
        backend.arm()
        backend.write(backend.zero_command)
        return True
    except LabError:
        return False
    finally:
        with contextlib.suppress(Exception):
            backend.close()


#: how long the exit status of a process whose sentinel fired may take to be known
_EXIT_STATUS_WAIT_S = 2.0


def describe_exit(proc: Any) -> str:
    """``killed by SIGKILL`` or ``exit code 3`` for a process whose sentinel fired.

    Another thread may be reaping it at the same moment (the daemon's supervisor asks ``is_alive``
    every 10 ms): the loser's ``waitpid`` fails and reads "no status" until the winner has stored it,
    so the status is polled for, with a bound, rather than read once.
    """
    deadline = time.monotonic() + _EXIT_STATUS_WAIT_S
    while (code := proc.exitcode) is None and time.monotonic() < deadline:
        time.sleep(0.002)
    if code is None:
        return "exit status unknown"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"
