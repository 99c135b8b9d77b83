"""The ASGI layer before routing: arrival time, who is asking, the body-size cap, the e-stop nothing delays.

Every HTTP request is stamped with its arrival (``CLOCK_MONOTONIC`` ns, :data:`ARRIVED_NS`) before
anything else runs, so ``latency_ms`` of ``POST /estop`` counts from there. Who is asking is then
decided once, by :func:`labd.api.auth.authenticate`, and kept in the scope (:data:`labd.api.auth.AUTH`)
for the route's role check and the audit trail. A key not seen before is checked (one scrypt) off the
event loop.

A state-changing request (any method but GET/HEAD/OPTIONS) from nobody, or with a refused key, is
answered 401/403 (400 for two ``Authorization`` headers) here, before a byte of its body is read, so
even a malformed body learns nothing; whether the caller's role suffices is the route's to say.

Bodies of signed-in requests are capped at ``api.max_body_bytes``: a ``Content-Length`` above the cap is
answered 413 before a byte of the body is read; a body without one (chunked) is read until it passes
the cap and then refused the same way. The app sees the body already read (at most the cap is ever
held), so no handler can be made to buffer more.

``POST /estop`` from any signed-in user (a viewer too) latches the e-stop here, at arrival, before
routing and before the request waits for anything; the route then only waits for the loop's
confirmation and answers.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from labd.api.auth import (
    AUTH,
    NO_TOKEN,
    SAFE_METHODS,
    KeyCheck,
    Principal,
    Refusal,
    authenticate,
    bearer_key,
    estop_caller,
)

log = logging.getLogger("labd.api")

#: scope key of the request's arrival time (time.monotonic_ns())
ARRIVED_NS = "labd.arrived_ns"
#: scope key set when the guard has already requested the e-stop for this request
ESTOP_REQUESTED = "labd.estop_requested"

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]


class RequestGuard:
    """ASGI middleware wrapping the whole app (see the module docstring)."""

    def __init__(
        self,
        app: Callable[[Scope, Receive, Send], Awaitable[None]],
        *,
        max_body_bytes: int,
        keys: Callable[[], KeyCheck],
        estop_now: Callable[[], None],
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.keys = keys
        self.estop_now = estop_now

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        scope[ARRIVED_NS] = time.monotonic_ns()
        who = scope[AUTH] = await self._who(scope)
        if scope["method"] == "POST" and scope["path"] == "/estop":
            who = scope[AUTH] = estop_caller(who)  # the e-stop does not wait for a readable database
        if scope["method"] in SAFE_METHODS:
            await self.app(scope, receive, send)
            return
        if not isinstance(who, Principal):
            await _refuse(send, who or Refusal(401, NO_TOKEN))
            return
        if scope["method"] == "POST" and scope["path"] == "/estop":
            try:
                self.estop_now()  # shared-memory words and a signal: microseconds, on this thread
                scope[ESTOP_REQUESTED] = True
            except Exception:  # the route tries again (and reports why) through the daemon
                log.exception("e-stop at arrival failed; the route retries")
        declared = _content_length(scope)
        if declared is not None and declared > self.max_body_bytes:
            await self._too_large(send, declared)
            return
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                await self._too_large(send, None)
                return
            chunks.append(chunk)
            more = bool(message.get("more_body", False))
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: wait for the disconnect, as the server would

        await self.app(scope, replay, send)

    async def _who(self, scope: Scope) -> Principal | Refusal | None:
        keys = self.keys()
        headers = list(scope.get("headers") or ())
        key = bearer_key(headers)
        if isinstance(key, str) and not keys.quick(key):
            # the first use of a key costs one scrypt (tens of ms): not on the event loop, nor in the
            # worker pool that slow requests may have filled
            return await asyncio.get_running_loop().run_in_executor(None, authenticate, keys, headers)
        return authenticate(keys, headers)

    async def _too_large(self, send: Send, declared: int | None) -> None:
        got = f"{declared} bytes" if declared is not None else "more"
        limit = self.max_body_bytes
        message = f"request body too large: {got}, the limit is api.max_body_bytes = {limit} bytes"
        body = json.dumps({"message": message, "detail": message}).encode()
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
            (b"connection", b"close"),  # the rest of the body is never read
        ]
        await send({"type": "http.response.start", "status": 413, "headers": headers})
        await send({"type": "http.response.body", "body": body})


async def _refuse(send: Send, refusal: Refusal) -> None:
    body = json.dumps({"message": refusal.message, "detail": refusal.message}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if refusal.status == 401:
        headers.append((b"www-authenticate", b"Bearer"))
    await send({"type": "http.response.start", "status": refusal.status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers") or ():
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
