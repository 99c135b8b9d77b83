"""The one embedded database: where it lives, how it opens (WAL), and its versioned schema.

The schema is :data:`MIGRATIONS`, applied in order from ``PRAGMA user_version``: an empty file becomes the
newest schema, a file of an earlier version is brought forward, a file from a newer labd is refused.
Every error is a :class:`StateError` naming the file and what went wrong (``problem``: locked,
read-only, full, corrupt…), never a raw ``sqlite3`` one. Reads have a connection of their own, so a
write waiting for another process's lock never holds up ``GET /runs`` or a key check.
"""

from __future__ import annotations

import os
import re
import sqlite3
import stat
import threading
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any
from urllib.parse import quote

from labd.core.errors import LabError

#: the database's file name inside ``state.dir``
DB_NAME = "labd.sqlite3"

#: schema steps; version N is the database after the first N (``PRAGMA user_version``)
MIGRATIONS: tuple[str, ...] = (
    # 1: people and their API keys (scrypt hashes, never the keys themselves)
    """
    CREATE TABLE users (
        name TEXT PRIMARY KEY,
        role TEXT NOT NULL CHECK (role IN ('viewer', 'operator', 'admin')),
        key_id TEXT NOT NULL UNIQUE,
        key_salt BLOB NOT NULL,
        key_hash BLOB NOT NULL,
        created_at REAL NOT NULL,
        key_set_at REAL NOT NULL,
        disabled_at REAL
    );
    """,
    # 2: the audit trail of state-changing requests and failed sign-ins
    """
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        at REAL NOT NULL,
        user TEXT NOT NULL,
        address TEXT NOT NULL,
        action TEXT NOT NULL,
        status INTEGER NOT NULL,
        outcome TEXT NOT NULL,
        detail TEXT NOT NULL DEFAULT ''
    );
    CREATE INDEX audit_at ON audit (at);
    CREATE INDEX audit_user_at ON audit (user, at);
    """,
    # 3: the run queue (each item's request as accepted, who queued it, and how it went)
    """
    CREATE TABLE queue (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        position INTEGER NOT NULL,
        request TEXT NOT NULL,
        queued_by TEXT NOT NULL,
        queued_at REAL NOT NULL,
        state TEXT NOT NULL CHECK (state IN
            ('pending', 'running', 'done', 'failed', 'aborted', 'interrupted', 'removed')),
        run_id TEXT,
        started_at REAL,
        ended_at REAL,
        error TEXT
    );
    CREATE INDEX queue_state_position ON queue (state, position);
    """,
    # 4: the run catalogue (one row per run, its summary's numbers beside it to filter and sort on)
    """
    CREATE TABLE runs (
        id INTEGER PRIMARY KEY,
        run_id TEXT NOT NULL UNIQUE,
        rig TEXT NOT NULL,
        kind TEXT NOT NULL,
        controller TEXT NOT NULL,
        started_by TEXT NOT NULL,
        label TEXT NOT NULL,
        started_at REAL NOT NULL,
        ended_at REAL,
        status TEXT NOT NULL,
        log_state TEXT NOT NULL
    );
    CREATE INDEX runs_started ON runs (started_at, label);
    CREATE INDEX runs_status_started ON runs (status, started_at);
    CREATE INDEX runs_user_started ON runs (started_by, started_at);
    CREATE INDEX runs_rig_started ON runs (rig, started_at);
    CREATE INDEX runs_kind_started ON runs (kind, started_at);
    CREATE TABLE run_docs (
        run INTEGER PRIMARY KEY REFERENCES runs (id) ON DELETE CASCADE,
        doc TEXT NOT NULL
    );
    CREATE TABLE run_metrics (
        run INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
        name TEXT NOT NULL,
        value REAL NOT NULL,
        PRIMARY KEY (run, name)
    ) WITHOUT ROWID;
    CREATE INDEX run_metrics_name_value ON run_metrics (name, value, run);
    """,
    # 5: an index for every filter and every column sort, each ending in the row id (the tie-break), so a
    # page is a walk down one index and never a sort of the whole table
    """
    DROP INDEX runs_started;
    CREATE INDEX runs_started ON runs (started_at, id, label);
    CREATE INDEX runs_ended ON runs (ended_at);
    CREATE INDEX runs_controller_started ON runs (controller, started_at);
    """,
)

#: the tables and indexes the newest schema has
SCHEMA_NAMES = frozenset(re.findall(r"CREATE (?:TABLE|INDEX) (\w+)", "".join(MIGRATIONS)))

#: the page cache (KiB): the catalogue's indexes of 100 000 runs stay in memory
CACHE_KIB = 65536
#: milliseconds a statement waits for another connection's lock before it fails
BUSY_TIMEOUT_MS = 2000


#: what went wrong, by SQLite's primary result code
PROBLEMS = {
    sqlite3.SQLITE_BUSY: "locked",
    sqlite3.SQLITE_LOCKED: "locked",
    sqlite3.SQLITE_READONLY: "read-only",
    sqlite3.SQLITE_FULL: "full",
    sqlite3.SQLITE_CORRUPT: "corrupt",
    sqlite3.SQLITE_NOTADB: "corrupt",
    sqlite3.SQLITE_CANTOPEN: "cannot open",
    sqlite3.SQLITE_IOERR: "I/O error",
}

_WHY = {
    "locked": f"another process holds it longer than {BUSY_TIMEOUT_MS} ms; only labd serve should open it",
    "read-only": "the file or its folder is read-only",
    "full": "the database is full (state.max_bytes) or the disk is",
    "corrupt": "the file is damaged; the next labd serve moves it aside and starts a new one",
}


class StateError(LabError, RuntimeError):
    """The state database cannot be opened, read or written (the message names the file).

    ``path`` is the database file (None for a bad ``state.dir``); ``problem`` is one of
    :data:`PROBLEMS`' values, ``not a file``, ``too new`` or ``error``.
    """

    def __init__(self, message: str, *, path: Path | None = None, problem: str = "error") -> None:
        super().__init__(message)
        self.path = path
        self.problem = problem


def state_dir(configured: str) -> Path:
    """``state.dir``, else systemd's ``$STATE_DIRECTORY`` (its first entry), else the XDG state folder."""
    if configured.strip():
        return Path(os.path.expanduser(configured.strip()))
    systemd = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    if systemd:
        return Path(systemd)
    xdg = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(xdg) / "labd"


class Database:
    """The state database: a write connection and a read connection, each shared by the daemon's
    threads under a lock of its own (in WAL mode a read never waits for a write).

    Writes run in ``BEGIN IMMEDIATE`` transactions that are committed (``synchronous = FULL``) before
    :meth:`write` returns, so what a request changed is on disk before the request is answered.
    """

    def __init__(self, path: Path, connection: sqlite3.Connection) -> None:
        self.path = path
        self._conn = connection
        self._lock = threading.Lock()
        self._reader: sqlite3.Connection | None = None
        self._read_lock = threading.Lock()

    @classmethod
    def open(cls, directory: Path, *, max_bytes: int = 0) -> Database:
        """Open (creating the folder 0700 and the file if missing) and migrate to the newest schema.

        ``max_bytes`` > 0 caps the file (SQLite's ``max_page_count``): past it a write is refused as
        ``full`` and the disk keeps its room for the run logs.
        """
        path = directory / DB_NAME
        _own_folder(directory)
        try:
            info = os.lstat(path)
        except FileNotFoundError:
            pass
        except OSError as err:
            raise StateError(f"state database {path}: {err.strerror}", path=path) from err
        else:
            if not stat.S_ISREG(info.st_mode):
                raise StateError(
                    f"state database {path}: not a regular file (links are not followed)",
                    path=path,
                    problem="not a file",
                )
        db = cls(path, _connect(path))
        try:
            db._prepare(max_bytes)
        except BaseException:
            db.close()
            raise
        return db

    def _prepare(self, max_bytes: int) -> None:
        with self._errors("cannot open it"):
            # private to its owner; a write bit taken away (a read-only file) is not given back
            os.chmod(self.path, stat.S_IMODE(os.lstat(self.path).st_mode) & 0o600)
            mode = self._conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StateError(
                    f"state database {self.path}: WAL mode refused (journal_mode {mode})", path=self.path
                )
            self._conn.execute("PRAGMA synchronous = FULL")
            self._conn.execute("PRAGMA foreign_keys = ON")
            self._conn.execute(f"PRAGMA cache_size = -{CACHE_KIB}")
            self._migrate()
            if max_bytes > 0:
                page = int(self._conn.execute("PRAGMA page_size").fetchone()[0])
                self._conn.execute(f"PRAGMA max_page_count = {max(1, max_bytes // page)}")
            self._reader = _connect(self.path)
            self._reader.execute("PRAGMA query_only = ON")
            self._reader.execute(f"PRAGMA cache_size = -{CACHE_KIB}")

    def check(self) -> list[str]:
        """SQLite's ``quick_check`` and the schema's tables and indexes all there: empty when the file
        is sound, else what is wrong."""
        with self._lock, self._errors("cannot check it"):
            rows = [str(r[0]) for r in self._conn.execute("PRAGMA quick_check(20)")]
            present = {str(r[0]) for r in self._conn.execute("SELECT name FROM sqlite_master")}
        damage = [] if rows == ["ok"] else rows
        missing = sorted(SCHEMA_NAMES - present)
        return damage + ([f"missing from the schema: {', '.join(missing)}"] if missing else [])

    @property
    def version(self) -> int:
        with self._lock, self._errors("cannot read its schema version"):
            return int(self._conn.execute("PRAGMA user_version").fetchone()[0])

    def _migrate(self) -> None:
        current = int(self._conn.execute("PRAGMA user_version").fetchone()[0])
        if current > len(MIGRATIONS):
            raise StateError(
                f"state database {self.path}: schema version {current} is newer than this labd's "
                f"{len(MIGRATIONS)} (made by a later labd; upgrade, or point state.dir elsewhere)",
                path=self.path,
                problem="too new",
            )
        for version in range(current + 1, len(MIGRATIONS) + 1):
            # one transaction per step: a failed step leaves the database at the step before it
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                for statement in _statements(MIGRATIONS[version - 1]):
                    self._conn.execute(statement)
                self._conn.execute(f"PRAGMA user_version = {version}")
                self._conn.execute("COMMIT")
            except BaseException:
                self._rollback()
                raise

    def read(self, sql: str, params: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        """One statement on the read connection (WAL: it never waits for a writer)."""
        assert self._reader is not None, "read before the database was prepared"
        with self._read_lock, self._errors("cannot read it"):
            cursor = self._reader.cursor()
            cursor.row_factory = sqlite3.Row
            return list(cursor.execute(sql, params))

    @contextmanager
    def write(self) -> Iterator[sqlite3.Cursor]:
        """A write transaction, committed on leaving the block (rolled back on an exception)."""
        with self._lock, self._errors("cannot write it"):
            cursor = self._conn.cursor()
            cursor.execute("BEGIN IMMEDIATE")
            try:
                yield cursor
                cursor.execute("COMMIT")
            except BaseException:
                self._rollback()
                raise

    def _rollback(self) -> None:
        """Undo the open transaction, if SQLite has not already (it does on a full disk): the error that
        ended it is the one to report, not this."""
        if self._conn.in_transaction:
            with suppress(sqlite3.Error):
                self._conn.execute("ROLLBACK")

    def close(self) -> None:
        with self._read_lock:
            if self._reader is not None:
                self._reader.close()
        with self._lock:
            self._conn.close()

    @contextmanager
    def _errors(self, doing: str) -> Iterator[None]:
        try:
            yield
        except sqlite3.Error as err:
            problem = problem_of(err)
            raise StateError(
                f"state database {self.path}: {doing} ({_reason(err, problem)})",
                path=self.path,
                problem=problem,
            ) from err
        except OSError as err:
            raise StateError(f"state database {self.path}: {doing} ({err.strerror})", path=self.path) from err


def problem_of(err: sqlite3.Error) -> str:
    """``locked``, ``read-only``, ``full``, ``corrupt``… from the error's SQLite code."""
    code = getattr(err, "sqlite_errorcode", None)
    if isinstance(code, int) and code & 0xFF in PROBLEMS:
        return PROBLEMS[code & 0xFF]
    if any(f"no such {what}" in str(err) for what in ("table", "column", "index")):
        return "corrupt"  # a table of the schema is missing: the file is not what its version says
    return "error"


def _connect(path: Path) -> sqlite3.Connection:
    uri = f"file:{quote(str(path))}?nofollow=1"
    try:
        return sqlite3.connect(
            uri, uri=True, isolation_level=None, check_same_thread=False, timeout=BUSY_TIMEOUT_MS / 1e3
        )
    except sqlite3.Error as err:
        problem = problem_of(err)
        raise StateError(
            f"state database {path}: cannot open it ({_reason(err, problem)})", path=path, problem=problem
        ) from err


def _own_folder(directory: Path) -> None:
    """The state folder: made 0700 if missing; an existing one must be a real directory, not a link."""
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        info = os.lstat(directory)
    except OSError as err:
        raise StateError(f"state.dir: {directory}: {err.strerror}") from err
    if not stat.S_ISDIR(info.st_mode):
        raise StateError(
            f"state.dir: {directory} is not a directory (links are not followed)", problem="not a file"
        )


def _statements(script: str) -> list[str]:
    return [s.strip() for s in script.split(";") if s.strip()]


def _reason(err: sqlite3.Error, problem: str) -> str:
    why = _WHY.get(problem)
    return f"{err}: {why}" if why else str(err)
