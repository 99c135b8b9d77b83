"""The audit trail: who did what, when, from where, and how it ended; kept across restarts."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

from labd.state.db import Database

#: the longest action or detail text kept (a hostile path is cut, not stored whole)
MAX_TEXT = 200
#: the most entries one query returns
MAX_LIMIT = 1000


@dataclass(frozen=True)
class AuditEntry:
    """One recorded request. ``user`` is ``-`` when nobody signed in."""

    id: int
    at: float
    user: str
    address: str
    action: str
    status: int
    outcome: str
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


#: the status of an entry written before its request ran, not yet given its outcome
BEGUN = 0


def outcome_of(status: int) -> str:
    """``begun`` (not answered yet), ``ok``, ``denied`` (401/403), ``refused`` (another 4xx) or ``error``."""
    if status == BEGUN:
        return "begun"
    if status < 400:
        return "ok"
    if status in (401, 403):
        return "denied"
    return "refused" if status < 500 else "error"


class AuditTrail:
    """Appends entries (committed before :meth:`record` returns) and answers filtered queries."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def record(
        self, *, user: str, address: str, action: str, status: int, detail: str = "", at: float | None = None
    ) -> None:
        with self.db.write() as cur:
            cur.execute(
                "INSERT INTO audit (at, user, address, action, status, outcome, detail) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    time.time() if at is None else at,
                    user[:MAX_TEXT],
                    address[:MAX_TEXT],
                    action[:MAX_TEXT],
                    status,
                    outcome_of(status),
                    detail[:MAX_TEXT],
                ),
            )

    def begin(self, *, user: str, address: str, action: str, at: float | None = None) -> int:
        """An entry for a request about to run (outcome ``begun``), committed; its id for :meth:`finish`."""
        with self.db.write() as cur:
            cur.execute(
                "INSERT INTO audit (at, user, address, action, status, outcome, detail) "
                "VALUES (?, ?, ?, ?, ?, ?, '')",
                (
                    time.time() if at is None else at,
                    user[:MAX_TEXT],
                    address[:MAX_TEXT],
                    action[:MAX_TEXT],
                    BEGUN,
                    outcome_of(BEGUN),
                ),
            )
            return int(cur.lastrowid or 0)

    def finish(self, entry_id: int, *, status: int, detail: str = "") -> None:
        """The begun entry given its request's status, outcome and detail."""
        with self.db.write() as cur:
            cur.execute(
                "UPDATE audit SET status = ?, outcome = ?, detail = ? WHERE id = ?",
                (status, outcome_of(status), detail[:MAX_TEXT], entry_id),
            )

    def query(
        self,
        *,
        user: str | None = None,
        action: str | None = None,
        outcome: str | None = None,
        since: float | None = None,
        until: float | None = None,
        limit: int = 100,
    ) -> list[AuditEntry]:
        """Newest first, by arrival. ``action`` matches as a substring (``/estop``, ``POST /runs``)."""
        where: list[str] = []
        params: list[Any] = []
        if user is not None:
            where.append("user = ?")
            params.append(user)
        if action is not None:
            where.append("instr(action, ?) > 0")
            params.append(action)
        if outcome is not None:
            where.append("outcome = ?")
            params.append(outcome)
        if since is not None:
            where.append("at >= ?")
            params.append(since)
        if until is not None:
            where.append("at < ?")
            params.append(until)
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        rows = self.db.read(
            f"SELECT id, at, user, address, action, status, outcome, detail FROM audit {clause} "
            "ORDER BY at DESC, id DESC LIMIT ?",
            (*params, max(1, min(limit, MAX_LIMIT))),
        )
        return [AuditEntry(**dict(r)) for r in rows]
