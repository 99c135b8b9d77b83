"""The run queue as stored: items in order, who queued each, and how each went.

An item is ``pending`` until the daemon takes it, ``running`` from just *before* its run is submitted
(so a daemon killed at any moment leaves it ``running``, never ``pending`` a second time), then
``done``, ``failed`` or ``aborted`` as its run ended. :meth:`RunQueue.interrupt_running` at start-up
marks what was running ``interrupted``: it is never rerun by itself.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

from labd.core.errors import LabError
from labd.state.db import Database

FINISHED = ("done", "failed", "aborted", "interrupted")
#: finished items listed after the pending ones
HISTORY = 20


class QueueError(LabError, LookupError):
    """No pending item of that id (it ran, was removed, or never was)."""


@dataclass(frozen=True)
class QueueItem:
    id: int
    position: int
    request: dict[str, Any]
    queued_by: str
    queued_at: float
    state: str
    run_id: str | None
    started_at: float | None
    ended_at: float | None
    error: str | None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


_COLUMNS = "id, position, request, queued_by, queued_at, state, run_id, started_at, ended_at, error"


class RunQueue:
    """Items kept in the state database; every change is committed before it returns."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def add(self, request: dict[str, Any], queued_by: str) -> QueueItem:
        with self.db.write() as cur:
            cur.execute(
                "INSERT INTO queue (position, request, queued_by, queued_at, state) VALUES "
                "((SELECT COALESCE(MAX(position), 0) + 1 FROM queue), ?, ?, ?, 'pending')",
                (json.dumps(request, separators=(",", ":")), queued_by, time.time()),
            )
            item_id = cur.lastrowid
        return self.get(int(item_id or 0))

    def get(self, item_id: int) -> QueueItem:
        rows = self.db.read(f"SELECT {_COLUMNS} FROM queue WHERE id = ?", (item_id,))
        if not rows:
            raise QueueError(f"queue: no item {item_id}")
        return _item(rows[0])

    def pending(self) -> list[QueueItem]:
        """Pending items in the order they will run (the running one is not among them)."""
        rows = self.db.read(f"SELECT {_COLUMNS} FROM queue WHERE state = 'pending' ORDER BY position, id")
        return [_item(r) for r in rows]

    def running(self) -> QueueItem | None:
        rows = self.db.read(f"SELECT {_COLUMNS} FROM queue WHERE state = 'running' ORDER BY id LIMIT 1")
        return _item(rows[0]) if rows else None

    def history(self, limit: int = HISTORY) -> list[QueueItem]:
        """The latest finished items, newest first."""
        marks = ", ".join("?" * len(FINISHED))
        rows = self.db.read(
            f"SELECT {_COLUMNS} FROM queue WHERE state IN ({marks}) ORDER BY id DESC LIMIT ?",
            (*FINISHED, limit),
        )
        return [_item(r) for r in rows]

    def remove(self, item_id: int) -> QueueItem:
        with self.db.write() as cur:
            cur.execute("UPDATE queue SET state = 'removed' WHERE id = ? AND state = 'pending'", (item_id,))
            if cur.rowcount != 1:
                raise QueueError(f"queue: no pending item {item_id} (only pending items can be removed)")
        return self.get(item_id)

    def move(self, item_id: int, index: int) -> list[QueueItem]:
        """Put a pending item at ``index`` (0 = next to run; past the end = last); the new order."""
        with self.db.write() as cur:
            ids = [
                r[0]
                for r in cur.execute("SELECT id FROM queue WHERE state = 'pending' ORDER BY position, id")
            ]
            if item_id not in ids:
                raise QueueError(f"queue: no pending item {item_id} (only pending items can be moved)")
            ids.remove(item_id)
            ids.insert(max(0, min(index, len(ids))), item_id)
            base = cur.execute(
                "SELECT COALESCE(MIN(position), 0) FROM queue WHERE state = 'pending'"
            ).fetchone()[0]
            for offset, each in enumerate(ids):
                cur.execute("UPDATE queue SET position = ? WHERE id = ?", (base + offset, each))
        return self.pending()

    def take(self, item_id: int) -> None:
        """Mark an item running, committed before its run is submitted."""
        with self.db.write() as cur:
            cur.execute(
                "UPDATE queue SET state = 'running', started_at = ? WHERE id = ? AND state = 'pending'",
                (time.time(), item_id),
            )
            if cur.rowcount != 1:
                raise QueueError(f"queue: item {item_id} is no longer pending")

    def release(self, item_id: int) -> None:
        """Back to pending (its run could not start yet: another run got there first)."""
        with self.db.write() as cur:
            cur.execute(
                "UPDATE queue SET state = 'pending', started_at = NULL WHERE id = ? AND state = 'running'",
                (item_id,),
            )

    def started(self, item_id: int, run_id: str) -> None:
        with self.db.write() as cur:
            cur.execute("UPDATE queue SET run_id = ? WHERE id = ?", (run_id, item_id))

    def finish(self, item_id: int, state: str, error: str | None) -> None:
        with self.db.write() as cur:
            cur.execute(
                "UPDATE queue SET state = ?, ended_at = ?, error = ? WHERE id = ?",
                (state, time.time(), error, item_id),
            )

    def interrupt_running(self) -> list[QueueItem]:
        """At start-up: what was running when the daemon stopped is ``interrupted`` (never rerun)."""
        was = self.running()
        if was is None:  # nothing to mark: no write (a read-only database still lists its queue)
            return []
        with self.db.write() as cur:
            cur.execute(
                "UPDATE queue SET state = 'interrupted', ended_at = ?, "
                "error = COALESCE(error, 'the daemon stopped while it ran') WHERE state = 'running'",
                (time.time(),),
            )
        return [self.get(was.id)]


def _item(row: Any) -> QueueItem:
    return QueueItem(
        id=int(row["id"]),
        position=int(row["position"]),
        request=json.loads(row["request"]),
        queued_by=str(row["queued_by"]),
        queued_at=float(row["queued_at"]),
        state=str(row["state"]),
        run_id=row["run_id"],
        started_at=row["started_at"],
        ended_at=row["ended_at"],
        error=row["error"],
    )
