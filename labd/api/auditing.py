"""The ASGI layer that writes the audit trail: every state-changing request, and every refused key.

It sits outside the request guard and reads the guard's answer to "who is asking" from the scope. The
entry (who, when, from which address, method and path, status, the error's message) is committed
before the response starts, so an answered request is on record. A database that cannot be written
is one log line per request and never holds back the answer: an e-stop is answered all the same.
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

log = logging.getLogger("labd.api")

#: scope key a route may set to say what it did (``run 20260101-…``), kept in the entry's detail
AUDIT_DETAIL = "labd.audit_detail"


class AuditLayer:
    """ASGI middleware recording the requests :func:`audited` selects into the audit trail."""

    def __init__(self, app: Any, *, trail: Callable[[], AuditTrail | None]) -> None:
        self.app = app
        self.trail = trail

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        held: Message | None = None
        recorded = False

        async def record(status: int, body: bytes) -> None:
            nonlocal recorded
            recorded = True
            trail = self.trail()
            if trail is None or not audited(scope):
                return
            entry = _entry(scope, status, body)
            try:
                # the database's own lock serialises writers; not on the event loop, nor the worker pool
                await asyncio.get_running_loop().run_in_executor(None, lambda: trail.record(**entry))
            except LabError as err:
                log.error("audit trail not written for %s: %s", entry["action"], err)

        async def audited_send(message: Message) -> None:
            nonlocal held
            if recorded:
                await send(message)
            elif message["type"] == "http.response.start":
                held = message  # until the first body chunk: the error's message goes on record
            elif message["type"] == "http.response.body" and held is not None:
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


def _entry(scope: Scope, status: int, body: bytes) -> dict[str, Any]:
    who = scope.get(AUTH)
    client = scope.get("client")
    detail = str(scope.get(AUDIT_DETAIL, ""))
    if status >= 400 and not detail:
        detail = _message(body)
    return {
        "at": time.time(),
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
