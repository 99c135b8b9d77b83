"""The daemon's run manager: one rig, one run at a time, the e-stop, faults and reset.

The API never touches the backend or the loop: it asks :class:`Daemon`, which asks the rig process
(:class:`labd.loopproc.LoopProcess`). What it remembers about runs is :mod:`labd.api.history`; the thread
that watches the loop process (deaths, restarts, SIGTERM, the systemd watchdog) is
:mod:`labd.api.supervisor`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labd import __version__
from labd.api.bodies import echo
from labd.api.history import RunRecord, format_fault, load_history
from labd.api.notify import Notifier
from labd.api.supervisor import Supervisor
from labd.config import LabConfig
from labd.core.errors import ConfigError, HardwareError, LabError, LifecycleError, SafetyFault
from labd.runkinds import RunContext, RunKind, RunRequestBase
from labd.runs import RunSpec, RunState

if TYPE_CHECKING:
    from labd.loopproc import LoopProcess, LoopStatus

log = logging.getLogger("labd.daemon")

#: how long a SIGTERM waits for the active run to ramp to 0 V and close its log
SHUTDOWN_STOP_S = 10.0


#: how long POST /estop waits for the loop's confirmation that 0 V is written
ESTOP_CONFIRM_S = 0.1


@dataclass(frozen=True)
class EstopOutcome:
    faults: list[str]
    latency_s: float | None  # request arrival → 0 V written; None if not confirmed in ESTOP_CONFIRM_S
    zero_volts_monotonic_ns: int | None


class RunConflict(LabError):
    """A request that the rig's state does not allow right now (409)."""


class RunNotFound(LabError, LookupError):
    """No run with that id (404)."""


RigFactory = Callable[[LabConfig], "LoopProcess"]


def default_rig_factory(config: LabConfig) -> LoopProcess:
    from labd.loopproc import LoopProcess

    return LoopProcess(config)


class Daemon:
    """One rig, one run at a time, a history of runs, and the rig's latched faults."""

    def __init__(
        self,
        config: LabConfig,
        kinds: dict[str, RunKind[Any]],
        *,
        rig_factory: RigFactory = default_rig_factory,
        notifier: Notifier | None = None,
    ) -> None:
        self.config = config
        self.kinds = kinds
        self._rig_factory = rig_factory
        self.notifier = notifier or Notifier(address="")
        self._lock = threading.RLock()  # guards the history (short holds only)
        self._submit_lock = threading.Lock()  # one submit/reset at a time (may take a while)
        self._rig: LoopProcess | None = None
        self._runs: OrderedDict[str, RunRecord] = OrderedDict()
        self._active: str | None = None
        self._fault_counts: Counter[str] = Counter()  # latched faults by name, since start-up
        self._seen_faults: set[str] = set()
        self._daemon_faults: list[dict[str, Any]] = []  # latched by the daemon itself (see faults())
        self._stop = threading.Event()
        self._shutdown_requested = threading.Event()
        self._shutdown_done = threading.Event()
        self._started_at = time.time()
        self.supervisor = Supervisor(self)
        self.api_alive_at = time.monotonic()  # bumped by the event loop's heartbeat task
        # e-stops get their own threads: they never queue behind slow requests in the shared pool
        self.estop_executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="labd-estop")
        #: told of each run as it starts (on the request's thread) and as it ends or is analysed (on
        #: the monitor's: they must not block); the run catalogue listens
        self.run_listeners: list[Callable[[RunRecord], None]] = []

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the rig (its own process; backend disarmed at 0 V) and start the monitor."""
        self.load_history()
        rig = self._rig_factory(self.config)
        rig.add_death_callback(self.supervisor.on_rig_death)
        rig.start()
        self._rig = rig
        self.supervisor.start()

    def load_history(self) -> None:
        """Runs logged before this daemon started (newest ``api.max_runs_listed`` logs of ``log.dir``)."""
        for record in load_history(Path(self.config.log.dir), self.config.api.max_runs_listed):
            self._runs[record.run_id] = record

    def request_shutdown(self) -> None:
        """From the signal handler: the monitor stops the active run now, before requests drain."""
        self._shutdown_requested.set()

    @property
    def shutting_down(self) -> bool:
        return self._shutdown_requested.is_set() or self._stop.is_set()

    def close(self) -> None:
        """Stop the active run (ramp to 0 V, log finished), close the rig. Safe to call twice."""
        self._shutdown_requested.set()
        self._stop_active_run_for_shutdown()
        self._stop.set()
        self.supervisor.join(timeout=SHUTDOWN_STOP_S)
        rig, self._rig = self._rig, None
        if rig is not None:
            rig.close()
            self._refresh(rig)
        self.estop_executor.shutdown(wait=True)

    @property
    def rig(self) -> LoopProcess:
        rig = self._rig
        if rig is None:
            raise HardwareError("the rig is not open (the daemon is starting or stopping)")
        return rig

    # --- runs ------------------------------------------------------------------------------------
    def context(self) -> RunContext:
        info = self.rig.backend_info
        return RunContext(
            config=self.config,
            backend=str(info.get("backend", self.config.backend)),
            max_rate_hz=float(info.get("max_rate_hz", float("inf"))),
            supports_on_blocks=bool(info.get("supports_on_blocks", False)),
            log_dir=Path(self.config.log.dir),
        )

    def submit(self, request: RunRequestBase, *, started_by: str = "") -> RunRecord:
        """Validate (ConfigError: 422) and start a run (RunConflict: 409); returns once it is armed.

        ``started_by`` names the signed-in user in the run's record and its log's metadata."""
        from labd.loopproc import LoopBusyError

        if self.shutting_down:
            raise RunConflict("the daemon is shutting down")
        kind_name = str(getattr(request, "kind", ""))
        kind = self.kinds.get(kind_name)
        if kind is None:
            raise ConfigError(f"kind: unknown run kind {kind_name!r}")
        with self._submit_lock:
            rig = self.rig
            self._check_can_start(rig)
            spec: RunSpec = dataclasses.replace(kind.to_spec(request, self.context()), started_by=started_by)
            try:
                run_id = rig.submit(spec)
            except (LoopBusyError, SafetyFault) as err:
                raise RunConflict(str(err)) from err
            except LifecycleError as err:
                raise RunConflict(f"the rig cannot start a run: {err}") from err
            record = RunRecord(
                run_id=run_id,
                kind=spec.kind,
                state=RunState.RUNNING,
                created_at=time.time(),
                duration_s=_duration(spec, self.config),
                rate_hz=float(spec.rate_hz if spec.rate_hz is not None else self.config.loop.rate_hz),
                request=request.model_dump(mode="json", exclude_none=True),
                log_path=_log_path(spec, self.config, run_id),
                started_by=started_by,
                rig=self.config.rig.model,
                controller="" if kind.open_loop else str(spec.controller or self.config.controller.kind),
                label=spec.label,
            )
            with self._lock:
                self._runs[run_id] = record
                self._active = run_id
                self._trim_history()
        self._refresh(rig)
        self._tell(record)
        return record

    def _tell(self, record: RunRecord) -> None:
        for listener in self.run_listeners:
            try:
                listener(record)
            except Exception:  # a listener's failure is its own; the run goes on
                log.exception("run listener failed for %s", record.run_id)

    def _check_can_start(self, rig: LoopProcess) -> None:
        if not rig.alive:
            raise RunConflict("the loop process is not running; POST /reset restarts it")
        faults = self.faults()
        if faults:
            raise RunConflict(f"a fault is latched ({'; '.join(faults)}); POST /reset clears it")
        active = self.active_run
        if active is not None:
            raise RunConflict(f"run {active.run_id} is {active.state.value}")

    def runs(self) -> list[RunRecord]:
        """Newest first."""
        self._refresh(self._rig)
        with self._lock:
            return list(reversed(self._runs.values()))

    def run(self, run_id: str) -> RunRecord:
        self._refresh(self._rig)
        return self.record(run_id)

    def record(self, run_id: str) -> RunRecord:
        """The record as it stands (no call into the rig)."""
        with self._lock:
            record = self._runs.get(run_id)
        if record is None:
            raise RunNotFound(f"no run {echo(run_id)!r}")
        return record

    def stop(self, run_id: str) -> RunRecord:
        """Ramp the active run to 0 V and end it (409 when that run is not the active one)."""
        record = self.run(run_id)
        if record.state.finished:
            raise RunConflict(f"run {run_id} already ended ({record.state.value})")
        self.rig.stop_run(run_id, wait_s=0.0)
        with self._lock:
            if not record.state.finished:
                record.state = RunState.STOPPING
        return record

    @property
    def active_run(self) -> RunRecord | None:
        with self._lock:
            if self._active is None:
                return None
            record = self._runs[self._active]
            return None if record.state.finished else record

    def live(self) -> dict[str, Any] | None:
        """The latest x, x_d, θ, θ_d, volts of the active run (None when no run is active)."""
        rig = self._rig
        if rig is None or self.active_run is None:
            return None
        return rig.live()

    def status(self) -> LoopStatus:
        self._refresh(self._rig)
        return self.rig.status()

    # --- safety ----------------------------------------------------------------------------------
    def estop_request(self) -> None:
        """Latch the e-stop now (shared-memory words and a signal to the loop: microseconds).

        Called on the event loop at the request's arrival (labd.api.guard), before it is routed.
        """
        rig = self._rig
        if rig is not None:
            rig.estop(wait_s=0.0)

    def estop(self, *, arrived_ns: int | None = None, requested: bool = False) -> EstopOutcome:
        """0 V on the next tick, latched, in any state (with no run, and with a dead loop process).

        ``requested``: :meth:`estop_request` has already run for this request. Waits up to
        :data:`ESTOP_CONFIRM_S` for the loop to confirm the 0 V write; the latency counts from
        ``arrived_ns`` (the request's arrival, ``time.monotonic_ns()``) when given.
        """
        from labd.loopproc import zero_through_fresh_handle

        rig = self.rig
        t_call_ns = time.monotonic_ns()
        if not requested:
            rig.estop(wait_s=0.0)
        deadline = t_call_ns + round(ESTOP_CONFIRM_S * 1e9)
        done_ns = rig.estop_done_ns()
        while not done_ns and rig.alive and time.monotonic_ns() < deadline:
            time.sleep(0.0002)
            done_ns = rig.estop_done_ns()
        if not rig.alive:
            zero_through_fresh_handle(self.config, rig.backend_name)
        self._refresh(rig)
        start_ns = arrived_ns if arrived_ns is not None else t_call_ns
        latency_s = max(0.0, (done_ns - start_ns) * 1e-9) if done_ns else None
        return EstopOutcome(self.faults(), latency_s, done_ns or None)

    def reset(self) -> list[str]:
        """Clear latched faults (restarting a dead loop process); 409 unless at rest and disarmed."""
        from labd.loopproc import LoopBusyError

        with self._submit_lock:
            rig = self.rig
            self._refresh(rig)
            active = self.active_run
            if active is not None:
                raise RunConflict(f"run {active.run_id} is still {active.state.value}")
            if self.supervisor.restart_needed.is_set() or rig.status().lifecycle == "starting":
                raise RunConflict("the loop process is restarting; reset again in a moment")
            if not rig.alive:
                log.warning("reset: restarting the loop process")
                rig.start()
            try:
                rig.reset()
            except (LoopBusyError, SafetyFault, LifecycleError) as err:
                raise RunConflict(str(err)) from err
            with self._lock:
                self._daemon_faults.clear()
        return self.faults()

    def fault_dicts(self) -> list[dict[str, Any]]:
        """Latched faults, oldest first: the daemon's own, then the rig's."""
        rig = self._rig
        with self._lock:
            own = list(self._daemon_faults)
        return own + (list(rig.status().faults) if rig is not None else [])

    def faults(self) -> list[str]:
        return [format_fault(f) for f in self.fault_dicts()]

    # --- for the supervisor ------------------------------------------------------------------------
    def latch_daemon_fault(self, fault: dict[str, Any]) -> None:
        """A fault the daemon latches itself (a loop death while idle); cleared by :meth:`reset`."""
        with self._lock:
            self._daemon_faults.append(fault)

    def count_faults(self) -> None:
        """Count each newly latched fault once (``labd_faults_total``)."""
        names = {str(f.get("name", "fault")) for f in self.fault_dicts()}
        with self._lock:
            for name in names - self._seen_faults:
                self._fault_counts[name] += 1
            self._seen_faults = names

    def shutdown_pending(self) -> bool:
        """SIGTERM asked for a stop the supervisor has not carried out yet."""
        return self._shutdown_requested.is_set() and not self._shutdown_done.is_set()

    def healthy(self) -> bool:
        return self.supervisor.healthy()

    @property
    def loop_deaths(self) -> int:
        return self.supervisor.loop_deaths

    @property
    def death_noticed_at(self) -> float | None:
        """time.monotonic() the supervisor saw the loop process die."""
        return self.supervisor.death_noticed_at

    def stop_active_run_for_shutdown(self) -> None:
        self._stop_active_run_for_shutdown()

    def refresh(self) -> None:
        self._refresh(self._rig)

    def _stop_active_run_for_shutdown(self) -> None:
        rig = self._rig
        active = self.active_run
        if rig is not None and active is not None and rig.alive:
            log.info("stopping run %s for shutdown (ramp to 0 V, finish the log)", active.run_id)
            with contextlib.suppress(LabError, OSError):
                rig.stop_run(active.run_id, wait_s=SHUTDOWN_STOP_S)
            self._refresh(rig)
        self._shutdown_done.set()

    def _refresh(self, rig: LoopProcess | None) -> None:
        """Bring the active run's record up to date with the rig (cheap: shared words and a dict)."""
        if rig is None:
            return
        with self._lock:
            run_id = self._active
            if run_id is None:
                return
            record = self._runs[run_id]
            if record.state.finished:
                return
            result = rig.result(run_id)
            if result is None:
                return
            record.state = result.state
            record.log_path = result.log_path
            record.summary = dict(result.summary)
            record.ended_at = time.time()
            faults = [f for f in result.summary.get("faults") or [] if isinstance(f, dict)]
            if result.state is not RunState.DONE:
                reason = result.summary.get("stop_reason")
                record.error = "; ".join(format_fault(f) for f in faults) or (str(reason) if reason else None)
            kind = self.kinds.get(record.kind)
            if kind is not None and kind.after_run is not None and record.state is RunState.DONE:
                record.analysis_pending = True
                threading.Thread(
                    target=self._after_run, args=(kind, record), name="labd-after-run", daemon=True
                ).start()
        self._tell(record)

    def _after_run(self, kind: RunKind[Any], record: RunRecord) -> None:
        """The kind's work on the finished log (a sysid fit); never lets an error escape."""
        assert kind.after_run is not None and record.log_path is not None
        try:
            analysis = kind.after_run(self.config, record.kind, record.log_path)
        except Exception as err:  # a failed analysis must not take the daemon down
            log.exception("after-run analysis of %s failed", record.run_id)
            analysis = {"error": f"{type(err).__name__}: {err}"}
        with self._lock:
            record.analysis = dict(analysis)
            record.analysis_pending = False
        self._tell(record)

    def _trim_history(self) -> None:
        while len(self._runs) > self.config.api.max_runs_listed:
            oldest = next(iter(self._runs))
            if oldest == self._active:
                break
            del self._runs[oldest]

    # --- reporting -------------------------------------------------------------------------------
    @property
    def uptime_s(self) -> float:
        return time.time() - self._started_at

    @property
    def version(self) -> str:
        return __version__

    def runs_by_state(self) -> Counter[str]:
        with self._lock:
            return Counter(r.state.value for r in self._runs.values())

    def fault_counts(self) -> Counter[str]:
        with self._lock:
            return Counter(self._fault_counts)


def _duration(spec: RunSpec, config: LabConfig) -> float:
    if spec.duration_s is not None:
        return float(spec.duration_s)
    if spec.profile is not None:
        return spec.profile.duration_s
    return config.loop.duration_s


def _log_path(spec: RunSpec, config: LabConfig, run_id: str) -> Path:
    return Path(spec.out) if spec.out is not None else Path(config.log.dir) / f"{run_id}.mcap"
