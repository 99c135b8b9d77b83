"""The run catalogue: every run's id, rig, kind, controller, user, label, times, status, log state and
summary numbers, filtered, sorted and paged in SQL.

The rows of ``runs`` are narrow (what is filtered on), so a scan (a label's text) reads little; the
run as the API shows it (JSON) is in ``run_docs``, fetched for the page's ids only. The summary's
finite numbers go to ``run_metrics`` (one row each, indexed by name and value), so sorting on any of
them walks an index instead of decoding every run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from labd.state.db import Database

#: sort keys that are columns; any other name is a summary metric
COLUMN_SORTS = {"started_at": "r.started_at", "ended_at": "r.ended_at", "run_id": "r.run_id"}
# ties are broken by the row's id, which every index holds: a page is one walk down an index
MAX_PAGE = 500
#: the deepest ``offset``: an offset is walked past, row by row; deeper pages go on from ``after``
MAX_OFFSET = 10_000


@dataclass(frozen=True)
class CatalogueEntry:
    """One run as the catalogue keeps it."""

    run_id: str
    rig: str
    kind: str
    controller: str
    started_by: str
    label: str
    started_at: float
    ended_at: float | None
    status: str
    log_state: str
    metrics: dict[str, float]
    doc: dict[str, Any]


@dataclass(frozen=True)
class RunFilter:
    """What ``GET /runs`` may ask for; None = any."""

    rig: str | None = None
    user: str | None = None
    status: str | None = None
    kind: str | None = None
    controller: str | None = None
    label: str | None = None  # text the label contains (case-insensitive)
    since: float | None = None
    until: float | None = None
    sort: str = "started_at"
    descending: bool = True
    limit: int = 50
    offset: int = 0
    after: int | None = None  # the ``next_after`` of the page before: go on after that run


#: key of each page's run doc holding its place in the catalogue (what ``after`` takes), not shown
CURSOR = "_row"
_GONE = object()


def metrics_of(summary: dict[str, Any]) -> dict[str, float]:
    """The summary's finite numbers (bools and text left out)."""
    out: dict[str, float] = {}
    for key, value in summary.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        if math.isfinite(float(value)):
            out[str(key)] = float(value)
    return out


class Catalogue:
    def __init__(self, db: Database) -> None:
        self.db = db

    def upsert(self, entries: Iterable[CatalogueEntry]) -> int:
        """Add or replace runs, in one transaction; how many."""
        n = 0
        with self.db.write() as cur:
            for e in entries:
                _insert(cur, e)
                n += 1
        return n

    def replace_all(self, entries: Iterable[CatalogueEntry]) -> int:
        """The catalogue rebuilt: every row dropped and these written, in one transaction."""
        n = 0
        with self.db.write() as cur:
            cur.execute("DELETE FROM run_metrics")
            cur.execute("DELETE FROM run_docs")
            cur.execute("DELETE FROM runs")
            for e in entries:
                _insert(cur, e)
                n += 1
        return n

    def count(self) -> int:
        return int(self.db.read("SELECT COUNT(*) AS n FROM runs")[0]["n"])

    def query(self, f: RunFilter) -> list[dict[str, Any]]:
        """One page of runs (their ``doc``, with its place at :data:`CURSOR`), in the order asked for."""
        page = self._page_sql(f)
        if page is None:
            return []
        ids = [int(r["id"]) for r in self.db.read(*page)]
        if not ids:
            return []
        marks = ", ".join("?" * len(ids))
        docs = {
            int(r["run"]): json.loads(r["doc"])
            for r in self.db.read(f"SELECT run, doc FROM run_docs WHERE run IN ({marks})", tuple(ids))
        }
        return [{**docs[i], CURSOR: i} for i in ids if i in docs]

    def plan(self, f: RunFilter) -> list[str]:
        """SQLite's plan of the page's query (``EXPLAIN QUERY PLAN``), one line per step."""
        page = self._page_sql(f)
        if page is None:
            return []
        return [str(r["detail"]) for r in self.db.read(f"EXPLAIN QUERY PLAN {page[0]}", page[1])]

    def _page_sql(self, f: RunFilter) -> tuple[str, tuple[Any, ...]] | None:
        """The statement of a page's row ids and its parameters; None when ``after`` names no run."""
        where: list[str] = []
        params: list[Any] = []
        for column, value in (
            ("r.rig", f.rig), ("r.started_by", f.user), ("r.status", f.status), ("r.kind", f.kind),
            ("r.controller", f.controller),
        ):  # fmt: skip
            if value is not None:
                where.append(f"{column} = ?")
                params.append(value)
        if f.label is not None:  # LIKE folds ASCII case in C: 2.5× the speed of instr(lower(…))
            where.append("r.label LIKE ? ESCAPE '\\'")
            params.append(f"%{_like_escaped(f.label)}%")
        if f.since is not None:
            where.append("r.started_at >= ?")
            params.append(f.since)
        if f.until is not None:
            where.append("r.started_at < ?")
            params.append(f.until)
        direction = "DESC" if f.descending else "ASC"
        join = ""
        if f.sort in COLUMN_SORTS:
            key, tie = COLUMN_SORTS[f.sort], "r.id"
        else:  # a summary metric: runs without it are left out of a page sorted on it
            join = "JOIN run_metrics m ON m.run = r.id AND m.name = ?"
            params.insert(0, f.sort)
            key, tie = "m.value", "m.run"
        if f.after is not None:  # keyset: the rows past that run's (key, id), a range of the same index
            edge = self._key_of(f.after, f.sort)
            if edge is _GONE:
                return None
            # NULL (a run not ended) sorts first ascending, last descending, among themselves by id
            if edge is None and f.descending:
                where.append(f"({key} IS NULL AND {tie} < ?)")
                params.append(f.after)
            elif edge is None:
                where.append(f"(({key} IS NULL AND {tie} > ?) OR {key} IS NOT NULL)")
                params.append(f.after)
            elif f.descending:
                where.append(f"(({key}, {tie}) < (?, ?) OR {key} IS NULL)")
                params += [edge, f.after]
            else:
                where.append(f"({key}, {tie}) > (?, ?)")
                params += [edge, f.after]
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        return (
            f"SELECT r.id FROM runs r {join} {clause} ORDER BY {key} {direction}, {tie} {direction} "
            "LIMIT ? OFFSET ?",
            (*params, max(1, min(f.limit, MAX_PAGE)), max(0, min(f.offset, MAX_OFFSET))),
        )

    def _key_of(self, row_id: int, sort: str) -> object:
        """The sort key of the run a page goes on after (:data:`_GONE` if it is not in the catalogue)."""
        if sort in COLUMN_SORTS:
            column = COLUMN_SORTS[sort].removeprefix("r.")
            rows = self.db.read(f"SELECT {column} AS v FROM runs WHERE id = ?", (row_id,))
        else:
            rows = self.db.read(
                "SELECT value AS v FROM run_metrics WHERE run = ? AND name = ?", (row_id, sort)
            )
        return rows[0]["v"] if rows else _GONE


def select(entries: Sequence[CatalogueEntry], f: RunFilter) -> list[dict[str, Any]]:
    """What :meth:`Catalogue.query` answers, over entries held in memory (the database unreadable):
    the same filters, order and page; ties are broken by the entries' order, as the row id breaks them."""

    def wanted(e: CatalogueEntry) -> bool:
        for value, asked in (
            (e.rig, f.rig), (e.started_by, f.user), (e.status, f.status), (e.kind, f.kind),
            (e.controller, f.controller),
        ):  # fmt: skip
            if asked is not None and value != asked:
                return False
        if f.label is not None and _ascii_lower(f.label) not in _ascii_lower(e.label):
            return False
        if f.since is not None and e.started_at < f.since:
            return False
        return f.until is None or e.started_at < f.until

    picked = [(i, e) for i, e in enumerate(entries) if wanted(e)]
    if f.sort in COLUMN_SORTS:
        field = f.sort  # NULL (a run not ended) sorts first, as SQLite sorts it
        picked.sort(
            key=lambda p: (getattr(p[1], field) is not None, getattr(p[1], field) or 0, p[0]),
            reverse=f.descending,
        )
    else:  # runs without the metric are left out, as the SQL join leaves them out
        picked = [(i, e) for i, e in picked if f.sort in e.metrics]
        picked.sort(key=lambda p: (p[1].metrics[f.sort], p[0]), reverse=f.descending)
    start = max(0, f.offset)
    return [e.doc for _, e in picked[start : start + max(1, min(f.limit, MAX_PAGE))]]


_ASCII_LOWER = str.maketrans("ABCDEFGHIJKLMNOPQRSTUVWXYZ", "abcdefghijklmnopqrstuvwxyz")


def _ascii_lower(text: str) -> str:
    """Case folded as SQLite's LIKE folds it: A-Z only."""
    return text.translate(_ASCII_LOWER)


def _like_escaped(text: str) -> str:
    return text.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")


def _insert(cur: Any, e: CatalogueEntry) -> None:
    cur.execute(
        "INSERT INTO runs (run_id, rig, kind, controller, started_by, label, started_at, ended_at, status, "
        "log_state) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (run_id) DO UPDATE SET "
        "rig = excluded.rig, kind = excluded.kind, controller = excluded.controller, "
        "started_by = excluded.started_by, label = excluded.label, started_at = excluded.started_at, "
        "ended_at = excluded.ended_at, status = excluded.status, log_state = excluded.log_state "
        "RETURNING id",
        (
            e.run_id, e.rig, e.kind, e.controller, e.started_by, e.label, e.started_at, e.ended_at,
            e.status, e.log_state,
        ),
    )  # fmt: skip
    row_id = int(cur.fetchone()[0])
    cur.execute(
        "INSERT OR REPLACE INTO run_docs (run, doc) VALUES (?, ?)",
        (row_id, json.dumps(e.doc, separators=(",", ":"), allow_nan=False)),
    )
    cur.execute("DELETE FROM run_metrics WHERE run = ?", (row_id,))
    cur.executemany(
        "INSERT INTO run_metrics (run, name, value) VALUES (?, ?, ?)",
        [(row_id, name, value) for name, value in e.metrics.items()],
    )
