"""Opening the state database at start-up, and what happens when it is damaged.

A file SQLite cannot read, or one whose check finds damage (garbage written over a page, a table or
index of its schema missing), is moved aside as ``labd.sqlite3.corrupt-<UTC time>`` (its WAL with it)
and a new one is started. The users, the audit trail and the queue are copied into the new file when
their tables still read whole; the run catalogue is not copied (the daemon rebuilds it from the log
folder). :class:`Recovery` says what was kept and what was lost, for the log and ``GET /health``.
Any other failure (locked, read-only, full) is raised as it is: the file is left alone.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from labd.state.db import DB_NAME, Database, StateError

log = logging.getLogger("labd.state")

#: the tables copied from a damaged file when they read whole (the catalogue is rebuilt instead)
KEPT_TABLES = ("users", "audit", "queue")


@dataclass(frozen=True)
class Recovery:
    """A damaged database moved aside at start-up, and what the new one kept of it."""

    moved_to: Path
    reason: str
    kept: tuple[str, ...]
    lost: tuple[str, ...]

    @property
    def users_recreated(self) -> bool:
        """The users could not be read back: an admin must add them again (their old keys are gone)."""
        return "users" in self.lost


def open_state(
    directory: Path, *, max_bytes: int = 0, now: float | None = None
) -> tuple[Database, Recovery | None]:
    """The database of ``directory``, a damaged one replaced (see the module docstring)."""
    path = directory / DB_NAME
    try:
        db = Database.open(directory, max_bytes=max_bytes)
    except StateError as err:
        if err.problem != "corrupt":
            raise
        reason = str(err)
    else:
        try:
            damage = db.check()
        except StateError as err:
            if err.problem != "corrupt":
                db.close()
                raise
            damage = [str(err)]
        if not damage:
            return db, None
        db.close()
        reason = f"state database {path}: damaged ({'; '.join(damage[:3])})"
    rows, lost = _salvage(path)
    moved_to = _move_aside(path, time.time() if now is None else now)
    db = Database.open(directory, max_bytes=max_bytes)
    try:
        _restore(db, rows)
    except BaseException:
        db.close()
        raise
    recovery = Recovery(moved_to, reason, tuple(rows), lost)
    log.error(
        "%s: moved aside to %s and a new database started; kept: %s; lost: %s%s; the run catalogue is "
        "rebuilt from the log folder",
        reason,
        moved_to,
        ", ".join(recovery.kept) or "nothing",
        ", ".join(recovery.lost) or "nothing",
        " (users must be added again: only the token file's key works until then)"
        if recovery.users_recreated
        else "",
    )
    return db, recovery


def _salvage(path: Path) -> tuple[dict[str, tuple[list[str], list[tuple[Any, ...]]]], tuple[str, ...]]:
    """The tables of :data:`KEPT_TABLES` that read whole (columns, rows), and those that do not."""
    rows: dict[str, tuple[list[str], list[tuple[Any, ...]]]] = {}
    lost: list[str] = []
    try:
        # read-only: a damaged file is never written (nor its WAL checkpointed into it)
        conn = sqlite3.connect(f"file:{quote(str(path))}?mode=ro&nofollow=1", uri=True)
    except sqlite3.Error:
        return {}, KEPT_TABLES
    try:
        for table in KEPT_TABLES:
            try:
                cursor = conn.execute(f"SELECT * FROM {table}")
                data = cursor.fetchall()
                columns = [d[0] for d in cursor.description]
            except sqlite3.Error:
                lost.append(table)
            else:
                rows[table] = (columns, data)
    finally:
        conn.close()
    return rows, tuple(lost)


def _move_aside(path: Path, now: float) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now))
    target = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
    try:
        for suffix in ("-wal", "-shm"):  # the WAL belongs to the file: it goes along, under the new name
            side = path.with_name(path.name + suffix)
            if side.exists():
                os.rename(side, target.with_name(target.name + suffix))
        os.rename(path, target)
    except OSError as err:
        raise StateError(
            f"state database {path}: damaged, and it cannot be moved aside ({err.strerror})",
            path=path,
            problem="corrupt",
        ) from err
    return target


def _restore(db: Database, rows: dict[str, tuple[list[str], list[tuple[Any, ...]]]]) -> None:
    """The salvaged rows written into the new database, ids kept, in one transaction."""
    with db.write() as cur:
        for table, (columns, data) in rows.items():
            names = ", ".join(columns)
            marks = ", ".join("?" * len(columns))
            cur.executemany(f"INSERT INTO {table} ({names}) VALUES ({marks})", data)
