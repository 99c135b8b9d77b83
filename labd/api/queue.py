"""The queue runner: starts the next queued run as soon as the rig is ready, and pauses when it must.

A thread of the daemon (never the loop's) polls every :data:`POLL_S`: the running item's run, once it
ended, finishes the item; a run that did not end ``done`` (a fault, an e-stop, a stop) pauses the
queue, and so does any latched fault. Faults are never reset here: an operator resets, then resumes.
After a restart the queue is paused, so that nothing moves until an operator resumes it.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from fastapi.exceptions import RequestValidationError

from labd.api.daemon import Daemon, RunConflict, RunNotFound
from labd.core.errors import LabError
from labd.runkinds import RunRequestBase
from labd.runs import RunState
from labd.state.db import StateError
from labd.state.queue import QueueItem, RunQueue

log = logging.getLogger("labd.queue")

#: seconds between the runner's looks at the rig
POLL_S = 0.05


class QueueRunner:
    """Owns the queue's paused flag and its one running item."""

    def __init__(self, daemon: Daemon, queue: RunQueue, parse: Callable[[bytes], RunRequestBase]) -> None:
        self.daemon = daemon
        self.queue = queue
        self.parse = parse
        interrupted = queue.interrupt_running()
        self._lock = threading.Lock()
        self._paused = True
        self._reason: str | None = "the daemon started; nothing moves until an operator resumes the queue"
        if interrupted:
            item = interrupted[0]
            self._reason = (
                f"the daemon stopped while queue item {item.id} (run {item.run_id or 'not yet started'}) "
                "ran: it is marked interrupted and is not rerun; resume to go on with the next"
            )
            log.warning("queue: %s", self._reason)
        self._current: QueueItem | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="labd-queue", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def pause(self, reason: str) -> None:
        with self._lock:
            if not self._paused:
                log.info("queue paused: %s", reason)
            self._paused = True
            self._reason = reason

    def resume(self) -> None:
        """Go on with the next pending item; 409 while a fault is latched (reset first)."""
        faults = self.daemon.faults()
        if faults:
            raise RunConflict(f"a fault is latched ({'; '.join(faults)}); POST /reset, then resume the queue")
        with self._lock:
            self._paused = False
            self._reason = None

    def status(self) -> dict[str, Any]:
        with self._lock:
            paused, reason = self._paused, self._reason
        return {
            "paused": paused,
            "reason": reason,
            "running": None if (item := self.queue.running()) is None else item.as_dict(),
            "pending": [i.as_dict() for i in self.queue.pending()],
            "history": [i.as_dict() for i in self.queue.history()],
        }

    def _loop(self) -> None:
        while not self._stop.wait(POLL_S):
            try:
                self._step()
            except StateError as err:
                self.pause(f"the state database failed: {err}")
            except Exception as err:  # a bug must not end the runner silently: pause and say why
                log.exception("queue runner")
                self.pause(f"internal: {type(err).__name__}: {err}")

    def _step(self) -> None:
        current = self._current
        if current is not None:
            self._follow(current)
            return
        with self._lock:
            paused = self._paused
        faults = self.daemon.faults()
        if faults:
            if not paused:
                self.pause(f"a fault is latched ({'; '.join(faults)}); POST /reset, then resume")
            return
        daemon = self.daemon
        if paused or daemon.shutting_down or daemon.active_run is not None or not daemon.rig.alive:
            return
        pending = self.queue.pending()
        if not pending:
            return
        item = pending[0]
        self.queue.take(item.id)  # committed before the run is submitted: a crash leaves it running
        try:
            request = self.parse(json.dumps(item.request).encode())
            record = daemon.submit(request, started_by=item.queued_by)
        except RunConflict:  # a run started by hand got there first: the item waits its turn again
            self.queue.release(item.id)
            return
        except (LabError, ValueError, RequestValidationError) as err:
            message = " ".join(str(err).split())[:300] or type(err).__name__
            self.queue.finish(item.id, "failed", message)
            self.pause(f"queue item {item.id} was refused: {message}")
            return
        self.queue.started(item.id, record.run_id)
        self._current = replace(item, state="running", run_id=record.run_id)

    def _follow(self, item: QueueItem) -> None:
        assert item.run_id is not None
        try:
            record = self.daemon.run(item.run_id)
        except RunNotFound:
            record = None
        if record is not None and not record.state.finished:
            return
        state = "failed" if record is None else record.state.value
        error = "the run is no longer known to the daemon" if record is None else record.error
        self.queue.finish(item.id, state, error)
        self._current = None
        if record is None or record.state is not RunState.DONE:
            why = error or "no reason given"
            self.pause(f"queue item {item.id} (run {item.run_id}) ended {state}: {why}")
