"""The ASGI layers that write the audit trail: every state-changing request, and every refused key.

:class:`AuditGate` sits inside the request guard (it knows who is asking): a signed-in user's
state-changing request is put on the trail (outcome ``begun``) and committed *before* it runs; when the
trail cannot be written (the database locked, read-only, full, damaged, or missing) the request is
refused with 503 naming the database and what is wrong, and nothing is done. What takes the rig
towards 0 V (the e-stop, stopping a run, pausing the queue) is never refused: it runs, and its entry
is written after it, as the other layer does for a refused key.

:class:`AuditLayer` sits outside the guard and gives the entry its status, outcome and detail (the
error's message) before the response starts, or writes a whole entry for a refused key. When that
last write fails, the answer goes out as it is (the request ran; its begun entry names who did what)
and the journal has one line; the e-stop is answered first and recorded after.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from typing import Any

from labd.api.auth import AUTH, SAFE_METHODS, Principal, Refusal
from labd.api.guard import Message, Receive, Scope, Send
from labd.core.errors import LabError
from labd.state.audit import AuditTrail
from labd.state.db import StateError

log = logging.getLogger("labd.api")

#: scope key a route may set to say what it did (``run 20260101-…``), kept in the entry's detail
AUDIT_DETAIL = "labd.audit_detail"
#: scope key of the entry :class:`AuditGate` wrote before the request ran (its id), or :data:`REFUSED`
AUDIT_ENTRY = "labd.audit_entry"
#: the gate refused the request because the trail cannot be written: nothing more to record
REFUSED = -1
#: scope key of the time the request arrived: an entry is dated by it, not by when it was written
AUDIT_AT = "labd.audit_at"


class AuditGate:
    """ASGI middleware inside the request guard: no state change without its audit entry committed."""

    def __init__(
        self, app: Any, *, trail: Callable[[], AuditTrail | None], missing: Callable[[], StateError | None]
    ) -> None:
        self.app = app
        self.trail = trail
        self.missing = missing  # why there is no trail (the database did not open), for the 503

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _gated(scope):
            await self.app(scope, receive, send)
            return
        trail = self.trail()
        if trail is None:
            failure = self.missing()
            why = failure or "the daemon runs without a state database"
            scope[AUDIT_ENTRY] = REFUSED
            await _unavailable(send, f"not done, the audit trail cannot be written: {why}", failure)
            return
        begun = _entry(scope, 0, b"")
        try:
            entry_id = await asyncio.get_running_loop().run_in_executor(
                None,
                lambda: trail.begin(
                    user=begun["user"], address=begun["address"], action=begun["action"], at=begun["at"]
                ),
            )
        except StateError as err:
            log.error("refused %s by %s: audit trail not written: %s", begun["action"], begun["user"], err)
            scope[AUDIT_ENTRY] = REFUSED
            await _unavailable(send, f"not done, the audit trail cannot be written: {err}", err)
            return
        scope[AUDIT_ENTRY] = entry_id
        await self.app(scope, receive, send)


class AuditLayer:
    """ASGI middleware recording the requests :func:`audited` selects into the audit trail."""

    def __init__(self, app: Any, *, trail: Callable[[], AuditTrail | None]) -> None:
        self.app = app
        self.trail = trail

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        scope.setdefault(AUDIT_AT, time.time())
        held: Message | None = None
        recorded = False

        async def record(status: int, body: bytes) -> None:
            nonlocal recorded
            recorded = True
            trail = self.trail()
            begun = scope.get(AUDIT_ENTRY)
            if trail is None or not audited(scope) or begun == REFUSED:
                return
            entry = _entry(scope, status, body)

            def write() -> None:
                if isinstance(begun, int):
                    trail.finish(begun, status=status, detail=entry["detail"])
                else:
                    trail.record(**entry)

            try:
                # the database's own lock serialises writers; not on the event loop, nor the worker pool
                await asyncio.get_running_loop().run_in_executor(None, write)
            except LabError as err:
                log.error("audit trail: outcome %d of %s not written: %s", status, entry["action"], err)

        estop = scope["method"] == "POST" and scope.get("path") == "/estop"

        async def audited_send(message: Message) -> None:
            nonlocal held
            if recorded:
                await send(message)
            elif message["type"] == "http.response.start":
                held = message  # until the first body chunk: the error's message goes on record
            elif message["type"] == "http.response.body" and held is not None:
                if estop:  # never held up by the database: answered, then recorded
                    await send(held)
                    await send(message)
                    await record(int(held["status"]), message.get("body", b""))
                    return
                await record(int(held["status"]), message.get("body", b""))
                await send(held)
                await send(message)
            else:
                await send(message)

        await self.app(scope, receive, audited_send)
        if held is not None and not recorded:
            await record(int(held["status"]), b"")
            await send(held)


def audited(scope: Scope) -> bool:
    """State-changing requests, and any request whose key was refused (a failed sign-in)."""
    who = scope.get(AUTH)
    return scope["method"] not in SAFE_METHODS or (isinstance(who, Refusal) and who.failed_sign_in)


def _gated(scope: Scope) -> bool:
    """A signed-in user's state-changing request, except those that take the rig towards 0 V."""
    if scope["method"] in SAFE_METHODS or not isinstance(scope.get(AUTH), Principal):
        return False
    return not towards_safe(scope)


def towards_safe(scope: Scope) -> bool:
    """The e-stop, stopping a run, pausing the queue: never refused for want of an audit entry."""
    if scope["method"] != "POST":
        return False
    path = str(scope.get("path", ""))
    return path in ("/estop", "/queue/pause") or (path.startswith("/runs/") and path.endswith("/stop"))


def state_error_body(message: str, err: StateError | None) -> dict[str, Any]:
    """The JSON of a 503 for the state database: the message, and the file and what is wrong with it."""
    detail = None if err is None else {"database": str(err.path or ""), "problem": err.problem}
    return {"message": message, "detail": detail}


async def _unavailable(send: Send, message: str, err: StateError | None) -> None:
    body = json.dumps(state_error_body(" ".join(message.split()), err), ensure_ascii=True).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": 503, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def _entry(scope: Scope, status: int, body: bytes) -> dict[str, Any]:
    who = scope.get(AUTH)
    client = scope.get("client")
    detail = str(scope.get(AUDIT_DETAIL, ""))
    if status >= 400 and not detail:
        detail = _message(body)
    return {
        # the e-stop's entry is written after its answer: dated on arrival, it stays in order
        "at": float(scope.get(AUDIT_AT) or time.time()),
        "user": who.name if isinstance(who, Principal) else "-",
        "address": str(client[0]) if client else "",
        "action": f"{scope['method']} {scope.get('path', '')}",
        "status": status,
        "detail": detail,
    }


def _message(body: bytes) -> str:
    try:
        data = json.loads(body[:4096]) if body else {}
    except ValueError:
        return ""
    return str(data.get("message", "")) if isinstance(data, dict) else ""
