"""``/queue``: run requests waiting for the rig, in order; add, list, remove, move, pause, resume."""

# No ``from __future__ import annotations`` here, as in routes/runs.py: the body's validator is built
# at app creation from the registered run kinds.

import json
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from labd.api.auditing import AUDIT_DETAIL
from labd.api.bodies import parse_body
from labd.api.deps import CallerDep, OperatorAccess, ViewerAccess
from labd.api.queue import QueueRunner
from labd.api.routes.runs import request_adapter
from labd.api.schemas import ErrorBody
from labd.runkinds import RunKind
from labd.state.queue import QueueError

_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "no bearer token"},
    403: {"model": ErrorBody, "description": "a wrong key, or a role too low (the role needed is named)"},
    503: {"model": ErrorBody, "description": "the state database is not available"},
}


class QueueItemInfo(BaseModel):
    id: int
    position: int
    request: dict[str, Any] = Field(description="the run request as queued (the body of POST /runs)")
    queued_by: str
    queued_at: float = Field(description="Unix time (s)")
    state: str = Field(description="pending | running | done | failed | aborted | interrupted | removed")
    run_id: str | None = None
    started_at: float | None = None
    ended_at: float | None = None
    error: str | None = None


class QueueInfo(BaseModel):
    paused: bool
    reason: str | None = Field(None, description="why the queue is paused")
    running: QueueItemInfo | None = None
    pending: list[QueueItemInfo] = Field(description="in the order they will run")
    history: list[QueueItemInfo] = Field(description="the latest finished items, newest first")


class Move(BaseModel):
    model_config = ConfigDict(extra="forbid")

    index: int = Field(ge=0, le=1_000_000, description="0 = next to run; past the end = last")


def _runner(request: Request) -> QueueRunner:
    runner: QueueRunner | None = getattr(request.app.state, "queue", None)
    if runner is None:
        reason = getattr(request.app.state, "state_error", None) or "the daemon runs without one"
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=f"no run queue: {reason}")
    return runner


def _not_pending(err: QueueError) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=str(err))


def build_queue_router(kinds: dict[str, RunKind[Any]]) -> APIRouter:
    adapter = request_adapter(kinds)
    body_schema = adapter.json_schema(ref_template="#/components/schemas/{model}")
    body_schema.pop("$defs", None)  # the same models as POST /runs, already in the components
    router = APIRouter(prefix="/queue", tags=["queue"])

    @router.get(
        "",
        response_model=QueueInfo,
        dependencies=[ViewerAccess],
        responses=_ERRORS,
        summary="The queue: paused or not, the running item, the pending ones in order",
    )
    def get_queue(request: Request) -> QueueInfo:
        return QueueInfo.model_validate(_runner(request).status())

    @router.post(
        "",
        response_model=QueueItemInfo,
        status_code=status.HTTP_201_CREATED,
        dependencies=[OperatorAccess],
        responses={**_ERRORS, 422: {"model": ErrorBody, "description": "bad request: the field is named"}},
        summary="Queue a run (the body of POST /runs); it starts when its turn comes and the rig is ready",
        openapi_extra={
            "requestBody": {"required": True, "content": {"application/json": {"schema": body_schema}}}
        },
    )
    async def add(request: Request, who: CallerDep) -> QueueItemInfo:
        runner = _runner(request)
        raw = await request.body()  # already read, and capped, by labd.api.guard
        await run_in_threadpool(parse_body, raw, adapter)  # 422 now, not when its turn comes
        body = json.loads(raw)
        item = await run_in_threadpool(runner.queue.add, body, who.name if who else "-")
        request.scope[AUDIT_DETAIL] = f"queue item {item.id} ({body.get('kind', '?')})"
        return QueueItemInfo.model_validate(item.as_dict())

    @router.delete(
        "/{item_id}",
        response_model=QueueItemInfo,
        dependencies=[OperatorAccess],
        responses={**_ERRORS, 404: {"model": ErrorBody, "description": "no such pending item"}},
        summary="Remove a pending item",
    )
    def remove(request: Request, item_id: int) -> QueueItemInfo:
        try:
            item = _runner(request).queue.remove(item_id)
        except QueueError as err:
            raise _not_pending(err) from err
        request.scope[AUDIT_DETAIL] = f"queue item {item_id} removed"
        return QueueItemInfo.model_validate(item.as_dict())

    @router.post(
        "/{item_id}/move",
        response_model=list[QueueItemInfo],
        dependencies=[OperatorAccess],
        responses={**_ERRORS, 404: {"model": ErrorBody, "description": "no such pending item"}},
        summary="Move a pending item to another place; the pending items in their new order",
    )
    def move(request: Request, item_id: int, body: Move) -> list[QueueItemInfo]:
        try:
            items = _runner(request).queue.move(item_id, body.index)
        except QueueError as err:
            raise _not_pending(err) from err
        request.scope[AUDIT_DETAIL] = f"queue item {item_id} moved to {body.index}"
        return [QueueItemInfo.model_validate(i.as_dict()) for i in items]

    @router.post(
        "/pause",
        response_model=QueueInfo,
        dependencies=[OperatorAccess],
        responses=_ERRORS,
        summary="Pause the queue (the running run goes on; nothing new starts)",
    )
    def pause(request: Request, who: CallerDep) -> QueueInfo:
        runner = _runner(request)
        runner.pause(f"paused by {who.name if who else 'nobody'}")
        return QueueInfo.model_validate(runner.status())

    @router.post(
        "/resume",
        response_model=QueueInfo,
        dependencies=[OperatorAccess],
        responses={**_ERRORS, 409: {"model": ErrorBody, "description": "a fault is latched"}},
        summary="Resume the queue: the next pending item starts when the rig is ready",
    )
    def resume(request: Request) -> QueueInfo:
        runner = _runner(request)
        runner.resume()
        return QueueInfo.model_validate(runner.status())

    return router
