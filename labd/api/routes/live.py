"""``GET /live``: the active run as server-sent events, decimated to ``api.live_rate_hz`` (~50 Hz).

Events: ``run`` (run id, kind, rig, fields) once, then ``sample`` ``{"t_s", …}`` with the live scope's
fields (``GET /rig`` → ``scope.fields``, from the rig's axes and inputs: x, x_d, θ, θ_d, volts, ‖s‖,
bound B for the cart) at most
``live_rate_hz`` times a second, then ``end`` (run id, final state) when the run ends.
``curl -N -H "Authorization: Bearer $TOKEN" http://127.0.0.1:8400/live``.
"""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import StreamingResponse

from labd.api.deps import DaemonDep, ReadAccess
from labd.api.schemas import ErrorBody
from labd.dashboard.frames import LiveFrames

router = APIRouter(tags=["live"])


def _event(name: str, data: dict[str, Any]) -> bytes:
    return f"event: {name}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


@router.get(
    "/live",
    dependencies=[ReadAccess],
    response_class=StreamingResponse,
    responses={
        200: {"content": {"text/event-stream": {}}, "description": "server-sent events of the active run"},
        404: {"model": ErrorBody, "description": "no run is active"},
    },
    summary="Live stream of the active run (SSE)",
)
async def live(daemon: DaemonDep, request: Request) -> StreamingResponse:
    record = daemon.active_run
    if record is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail="no run is active")
    period_s = 1.0 / daemon.config.api.live_rate_hz

    async def stream() -> AsyncIterator[bytes]:
        # the scope's fields (GET /rig → scope) of the newest tick, and the supervisor's if it is on
        frames = LiveFrames(daemon, record.controller or None)
        try:
            async for chunk in _samples(frames):
                yield chunk
        finally:
            frames.close()

    async def _samples(frames: LiveFrames) -> AsyncIterator[bytes]:
        yield _event(
            "run",
            {
                "run_id": record.run_id,
                "kind": record.kind,
                "rate_hz": record.rate_hz,
                "rig": daemon.config.rig.model,
                "fields": list(frames.fields),
            },
        )
        last_t = math.nan
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        while not daemon.shutting_down:
            current = daemon.active_run
            if current is None or current.run_id != record.run_id:
                break
            frame = frames.latest()
            if frame is not None and frame.get("t_s") != last_t:
                last_t = frame.get("t_s", math.nan)
                yield _event("sample", {k: _finite(frame.get(k)) for k in frames.fields})
            if await request.is_disconnected():
                return
            # absolute deadlines: the stream keeps its rate instead of drifting by each poll's cost
            next_at = max(next_at + period_s, loop.time())
            await asyncio.sleep(next_at - loop.time())
        final = daemon.run(record.run_id)
        yield _event("end", {"run_id": final.run_id, "state": final.state.value, "error": final.error})

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


def _finite(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None
