"""The supervisor: a thread that watches the loop process for the daemon.

Not the event loop, so slow HTTP work cannot delay it: every :data:`MONITOR_PERIOD_S` it notices a
dead loop process (and latches ``loop_died`` if no run was active), restarts it, stops the active run
on SIGTERM, brings run records up to date, counts faults, and feeds the systemd watchdog while the
loop process is alive and the API's event loop beats.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import TYPE_CHECKING

from labd.core.errors import LabError

if TYPE_CHECKING:
    from labd.api.daemon import Daemon
    from labd.loopproc import LoopProcess

log = logging.getLogger("labd.daemon")

#: how often the monitor thread looks at the loop process
MONITOR_PERIOD_S = 0.01

#: seconds between attempts to restart a loop process that would not start
RESTART_RETRY_S = 5.0

#: the API counts as alive while its event loop beat within this many seconds
API_ALIVE_S = 5.0


class Supervisor:
    """Watches one daemon's rig process from its own thread."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.restart_needed = threading.Event()  # set by the rig's death callback
        self.loop_deaths = 0
        self.death_noticed_at: float | None = None  # time.monotonic() the monitor saw the death
        self._thread: threading.Thread | None = None
        self._last_watchdog = 0.0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="labd-monitor", daemon=True)
        self._thread.start()

    def join(self, timeout: float) -> None:
        """After the daemon's stop event is set."""
        if self._thread is not None:
            self._thread.join(timeout=timeout)
            self._thread = None

    def on_rig_death(self, rig: LoopProcess) -> None:
        """The rig's watcher has written 0 V and settled the dead run: restart the loop process."""
        self.restart_needed.set()

    def healthy(self) -> bool:
        """The loop process is alive and the API's event loop beat within the last few seconds."""
        rig = self.daemon._rig
        api_ok = time.monotonic() - self.daemon.api_alive_at < API_ALIVE_S
        return rig is not None and rig.alive and api_ok

    def _run(self) -> None:
        was_alive = True
        while not self.daemon._stop.wait(MONITOR_PERIOD_S):
            try:
                was_alive = self._tick(was_alive)
            except Exception:  # the monitor must outlive any surprise: it guards the loop process
                log.exception("monitor: unexpected error (continuing)")

    def _tick(self, was_alive: bool) -> bool:
        daemon = self.daemon
        rig = daemon._rig
        if rig is None:
            return was_alive
        alive = rig.alive
        if was_alive and not alive and not daemon._stop.is_set():
            self._on_loop_death(rig)
        if self.restart_needed.is_set() and not daemon.shutting_down:
            self._restart(rig)
            alive = rig.alive
        if daemon.shutdown_pending():
            daemon.stop_active_run_for_shutdown()
        with contextlib.suppress(LabError, OSError):
            daemon.refresh()
            daemon.count_faults()
        interval = daemon.notifier.watchdog_interval_s
        if interval is not None and daemon.config.api.watchdog:
            now = time.monotonic()
            if now - self._last_watchdog >= interval and self.healthy():
                daemon.notifier.watchdog()
                self._last_watchdog = now
        return alive

    def _on_loop_death(self, rig: LoopProcess) -> None:
        self.death_noticed_at = time.monotonic()
        self.loop_deaths += 1
        if self.daemon.active_run is None:
            # the rig latches loop_died for a run it loses; a death while idle latches here
            self.daemon.latch_daemon_fault(
                {"code": 13, "name": "loop_died", "t_s": 0.0, "message": "the loop process died while idle"}
            )
        log.error("the loop process (pid %s) died: run failed, 0 V through a fresh handle", rig.pid)
        self.daemon.notifier.status("loop process died; restarting it; fault latched until POST /reset")

    def _restart(self, rig: LoopProcess) -> None:
        self.restart_needed.clear()
        try:
            rig.start()  # a fresh loop process holding the backend disarmed at 0 V; faults stay latched
        except (LabError, OSError) as err:
            log.error("could not restart the loop process: %s (the watchdog stops; systemd restarts)", err)
            self.restart_needed.set()
            self.daemon._stop.wait(RESTART_RETRY_S)
            return
        log.info("loop process restarted (pid %s); POST /reset clears the latched fault", rig.pid)
        self.daemon.notifier.status(
            f"loop process restarted (pid {rig.pid}); fault latched until POST /reset"
        )
