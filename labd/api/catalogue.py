"""Keeps the run catalogue in step with the daemon: each run as it starts, ends and is analysed, and
the whole log folder when the catalogue is empty or an admin asks (``POST /runs/reindex``).

A run that starts is written at once (on the request's thread, so ``GET /runs`` lists it when
``POST /runs`` has answered); what the monitor thread reports (a run ended) is queued and written by
this module's own thread, so the monitor never waits for the disk.
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path

from labd.api.daemon import Daemon
from labd.api.history import RunRecord, load_history
from labd.api.routes.runs import entry_for
from labd.core.errors import LabError
from labd.state.catalogue import Catalogue

log = logging.getLogger("labd.catalogue")


class CatalogueSync:
    def __init__(self, daemon: Daemon, catalogue: Catalogue) -> None:
        self.daemon = daemon
        self.catalogue = catalogue
        self._pending: queue.SimpleQueue[object] = queue.SimpleQueue()  # records, or _REINDEX/_STOP
        self._reindex_lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="labd-catalogue", daemon=True)

    def start(self) -> None:
        """Listen to the daemon; rebuild from the log folder first if the catalogue is empty."""
        empty = self.catalogue.count() == 0
        self.daemon.run_listeners.append(self.note)
        self._thread.start()
        if empty:
            self._pending.put(_REINDEX)  # on this module's thread: the API answers meanwhile

    def close(self) -> None:
        if self.note in self.daemon.run_listeners:
            self.daemon.run_listeners.remove(self.note)
        self._pending.put(_STOP)
        if self._thread.is_alive():
            self._thread.join(10.0)

    def note(self, record: RunRecord) -> None:
        if record.state.finished:
            self._pending.put(record)
        else:
            self._write([record])

    def reindex(self) -> int:
        """Every log of ``log.dir`` read again (plus the runs the daemon knows), the catalogue rebuilt."""
        with self._reindex_lock:
            logged = {r.run_id: r for r in load_history(Path(self.daemon.config.log.dir), None, warn=False)}
            known = {r.run_id: r for r in self.daemon.runs()}  # newer, and kept with who started them
            for run_id, record in known.items():
                old = logged.get(run_id)
                if old is not None and not record.started_by:
                    record.started_by = old.started_by
                logged[run_id] = record
            count = self.catalogue.replace_all(entry_for(r) for r in logged.values())
        log.info("run catalogue rebuilt from %s: %d runs", self.daemon.config.log.dir, count)
        return count

    def _write(self, records: list[RunRecord]) -> None:
        try:
            self.catalogue.upsert(entry_for(r) for r in records)
        except LabError as err:
            log.error("run catalogue not updated for %s: %s", ", ".join(r.run_id for r in records), err)

    def _loop(self) -> None:
        while True:
            item = self._pending.get()
            if item is _STOP:
                return
            if item is _REINDEX:
                try:
                    self.reindex()
                except LabError as err:
                    log.error("run catalogue not rebuilt: %s", err)
                continue
            batch = [item]
            while not self._pending.empty() and len(batch) < 100:  # a burst in one transaction
                more = self._pending.get()
                if not isinstance(more, RunRecord):
                    self._pending.put(more)  # a stop or a reindex: handled on the next turn
                    break
                batch.append(more)
            self._write([r for r in batch if isinstance(r, RunRecord)])


_STOP = object()
_REINDEX = object()
