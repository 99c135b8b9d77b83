"""The loop process itself: open the backend, hold it disarmed at 0 V, serve run / reset / close.

:func:`loop_process_main` is the spawned process's entry point. It answers the owner
(:class:`labd.loopproc.LoopProcess`) with the records of :mod:`labd.loopproc.messages` and runs each
run with :func:`labd.loop.execute_run`, which hands every tick to the run's ring.
"""

from __future__ import annotations

import os
import time
from multiprocessing.connection import Connection
from typing import Any

from labd.config import LabConfig
from labd.core.errors import HardwareError, LabError, SafetyFault
from labd.loop import Ctl, LoopControl, LoopSignals, execute_run
from labd.loopproc import messages as msg
from labd.runs import ResolvedRun
from logs.ring import TickRing


def loop_process_main(conn: Connection, control: LoopControl, config: LabConfig, backend_name: str) -> None:
    """Entry point of the loop process: open the backend, then serve run/reset/close requests."""
    from hw.registry import open_backend
    from labd.config import backend_setup

    signals = LoopSignals(control)

    def on_sigusr1() -> None:  # e-stop while no run is armed: the output is already 0 V
        if not control[Ctl.ARMED]:
            control[Ctl.ESTOP_DONE_NS] = float(time.monotonic_ns())

    signals.on_idle_estop = on_sigusr1
    import controllers.pipeline  # noqa: F401 - imported now, so that the first run starts quickly

    backend = None
    with signals.installed():
        try:
            try:
                backend = open_backend(backend_name, backend_setup(config))
                backend.configure(period_s=1.0 / config.loop.rate_hz)
            except BaseException as err:  # report, then exit
                conn.send(msg.OpenFailed(portable(err)))
                return
            conn.send(
                msg.Ready(
                    {
                        "backend": backend_name,
                        "clock": backend.clock.value,
                        "max_rate_hz": backend.max_rate_hz,
                        "supports_on_blocks": backend.supports_on_blocks,
                        "pid": os.getpid(),
                    }
                )
            )
            backend_config = config
            owner_pid = os.getppid()
            while True:
                if signals.terminate:
                    return  # SIGTERM while idle (or during a run it ended): exit cleanly
                signals.signal_name = None  # a SIGINT only aborts the run it arrived in
                try:
                    request = _recv_interruptible(conn, signals, owner_pid)
                except EOFError:
                    return  # the owner is gone
                if request is None or isinstance(request, msg.Close):
                    return
                if isinstance(request, msg.StartRun):
                    resolved = request.resolved
                    if _backend_relevant(resolved.config) != _backend_relevant(backend_config):
                        backend.close()
                        backend = open_backend(backend_name, backend_setup(resolved.config))
                        backend_config = resolved.config
                    _serve_run(conn, control, backend, resolved, request.ring_name, signals, owner_pid)
                elif isinstance(request, msg.Reset):
                    try:
                        check_at_rest(backend, config)
                        conn.send(msg.ResetDone())
                    except LabError as err:
                        conn.send(msg.ResetRefused(portable(err)))
        finally:
            if backend is not None:
                backend.close()
            control[Ctl.ARMED] = 0.0


def _recv_interruptible(conn: Connection, signals: LoopSignals, owner_pid: int) -> msg.ToLoop | None:
    while True:
        if signals.terminate or os.getppid() != owner_pid:
            return None
        if conn.poll(0.1):
            request: msg.ToLoop = conn.recv()
            return request


def _backend_relevant(config: LabConfig) -> Any:
    return (config.backend, config.rig.model, config.sim.model_dump(), config.rig.model_dump())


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
        conn.send(msg.Refused(resolved.run_id, portable(err)))
        return
    accepted = {"sent": False}

    def on_armed(info: dict[str, Any]) -> None:
        accepted["sent"] = True
        conn.send(msg.Accepted(resolved.run_id, info))

    try:
        try:
            outcome = execute_run(
                resolved, backend, ring, control, on_armed=on_armed, signals=signals, owner_pid=owner_pid
            )
        except Exception as err:  # refused before arming (rate, pacing, controller config)
            if not accepted["sent"]:
                conn.send(msg.Refused(resolved.run_id, portable(err)))
                return
            raise
        try:
            conn.send(msg.Finished(resolved.run_id, outcome.state.value, outcome.summary, outcome.ticks))
        except OSError:  # the owner died (owner_died): the log, finished by the writer, has the verdict
            return
    finally:
        ring.close()


def check_at_rest(backend: Any, config: LabConfig, window_s: float = 0.1) -> None:
    """Raise SafetyFault unless the backend is disarmed and the cart is not moving."""
    from hw.base import Clock
    from labd.assembly import rig_model, sensors_section

    if backend.armed:
        raise SafetyFault("reset: the rig is still armed")
    measure = rig_model(config).measurement(sensors_section(config))

    def drive_position(s: Any) -> float:  # the first actuated axis: the cart, the beam, the wheel
        return measure(s.counts)[0]

    limit = config.safety.rest_velocity_mps
    if backend.clock is Clock.SIMULATED:
        # simulated time only passes when read: let the cart settle for up to 5 s of simulated time
        n_window = max(2, round(window_s / backend.period_s))
        xs: list[tuple[int, float]] = []
        max_reads = round(5.0 / backend.period_s)
        for _ in range(max_reads):
            s = backend.read()
            xs.append((s.t_ns, drive_position(s)))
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
    v = (drive_position(last) - drive_position(first)) / dt
    if abs(v) >= limit:
        raise SafetyFault(
            f"reset refused: the cart is moving ({v:+.3f} m/s ≥ {limit:g} m/s); wait until it rests"
        )


def portable(err: BaseException) -> BaseException:
    """An exception that survives pickling to the owner (LabError subclasses take one message)."""
    import pickle

    if isinstance(err, LabError):
        try:
            pickle.loads(pickle.dumps(err))
            return err
        except Exception:
            return LabError(f"{type(err).__name__}: {err}")
    return HardwareError(f"{type(err).__name__}: {err}")
