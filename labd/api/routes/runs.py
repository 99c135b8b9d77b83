"""``/runs``: start, list, inspect and stop runs, and download their MCAP logs."""

# No ``from __future__ import annotations`` here: the request body type is built at app creation
# from the registered run kinds, and FastAPI must see it as an object, not a string.

import logging
from typing import Annotated, Any, Literal, Union
from urllib.parse import quote

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from fastapi.responses import StreamingResponse
from pydantic import Field, TypeAdapter
from starlette.concurrency import run_in_threadpool

from labd.api.auditing import AUDIT_DETAIL
from labd.api.bodies import parse_body
from labd.api.daemon import RunNotFound
from labd.api.deps import AdminAccess, CallerDep, DaemonDep, ReadAccess, WriteAccess
from labd.api.files import fd_response
from labd.api.history import RunRecord, log_root
from labd.api.schemas import ErrorBody, Reindexed, RunCreated, RunInfo, RunList, RunStateName, RunStopped
from labd.core.safefiles import open_file
from labd.runkinds import RunKind
from labd.state.catalogue import (
    CURSOR,
    MAX_OFFSET,
    MAX_PAGE,
    Catalogue,
    CatalogueEntry,
    RunFilter,
    metrics_of,
    select,
)
from labd.state.db import StateError

log = logging.getLogger("labd.api")

_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "no bearer token"},
    403: {"model": ErrorBody, "description": "a wrong key, or a role too low (the role needed is named)"},
}


def run_info(record: RunRecord) -> RunInfo:
    return RunInfo(
        run_id=record.run_id,
        kind=record.kind,
        state=record.state.value,
        created_at=record.created_at,
        ended_at=record.ended_at,
        duration_s=record.duration_s,
        rate_hz=record.rate_hz,
        log_available=record.log_available,
        log_state=record.log_state,
        error=record.error,
        summary=_jsonable(record.summary),
        request=record.request,
        analysis=None if record.analysis is None else _jsonable(record.analysis),
        analysis_pending=record.analysis_pending,
        started_by=record.started_by or None,
    )


def entry_for(record: RunRecord) -> CatalogueEntry:
    """A run as the catalogue indexes it."""
    info = run_info(record)
    return CatalogueEntry(
        run_id=record.run_id,
        rig=record.rig,
        kind=record.kind,
        controller=record.controller,
        started_by=record.started_by,
        label=record.label,
        started_at=record.created_at,
        ended_at=record.ended_at,
        status=record.state.value,
        log_state=record.log_state,
        metrics=metrics_of(record.summary),
        doc=info.model_dump(mode="json"),
    )


def request_adapter(kinds: dict[str, RunKind[Any]]) -> TypeAdapter[Any]:
    """The validator of a run request: a union of the registered kinds, discriminated on ``kind``."""
    models = tuple(k.request_model for k in kinds.values())
    if not models:
        raise RuntimeError("no run kinds registered")
    request_type: Any = (
        models[0] if len(models) == 1 else Annotated[Union[models], Field(discriminator="kind")]  # noqa: UP007
    )
    return TypeAdapter(request_type)


def build_runs_router(kinds: dict[str, RunKind[Any]]) -> tuple[APIRouter, dict[str, Any]]:
    """The /runs router; ``POST /runs`` takes a union of the registered kinds, discriminated on ``kind``.

    Also returns the JSON-schema definitions of the request models, for the app's OpenAPI components.
    """
    # the body is decoded and validated in a worker thread (labd.api.bodies), not by FastAPI on the
    # event loop: so its schema is given to OpenAPI by hand, with the models it refers to
    adapter = request_adapter(kinds)
    body_schema = adapter.json_schema(ref_template="#/components/schemas/{model}")
    router = APIRouter(prefix="/runs", tags=["runs"])
    schema_defs: dict[str, Any] = body_schema.pop("$defs", {})

    @router.post(
        "",
        status_code=status.HTTP_201_CREATED,
        response_model=RunCreated,
        dependencies=[WriteAccess],
        responses={
            **_ERRORS,
            409: {"model": ErrorBody, "description": "a run is active or a fault is latched"},
            422: {"model": ErrorBody, "description": "bad request: the field and its limit are named"},
        },
        summary="Start a run",
        openapi_extra={
            "requestBody": {"required": True, "content": {"application/json": {"schema": body_schema}}}
        },
    )
    async def start_run(daemon: DaemonDep, request: Request, who: CallerDep) -> RunCreated:
        raw = await request.body()  # already read, and capped, by labd.api.guard
        by = who.name if who is not None else ""
        record = await run_in_threadpool(lambda: daemon.submit(parse_body(raw, adapter), started_by=by))
        request.scope[AUDIT_DETAIL] = f"run {record.run_id} ({record.kind})"
        return RunCreated(
            run_id=record.run_id,
            state=record.state.value,
            links={
                "run": f"/runs/{record.run_id}",
                "log": f"/runs/{record.run_id}/log",
                "stop": f"/runs/{record.run_id}/stop",
                "live": "/live",
            },
        )

    @router.get(
        "",
        response_model=RunList,
        dependencies=[ReadAccess],
        responses=_ERRORS,
        summary="List runs: filtered, sorted (by time or any summary metric) and paged",
    )
    def list_runs(
        daemon: DaemonDep,
        request: Request,
        rig: Annotated[str | None, Query(max_length=64)] = None,
        user: Annotated[str | None, Query(max_length=64, description="who started it")] = None,
        status: Annotated[RunStateName | None, Query()] = None,
        kind: Annotated[str | None, Query(max_length=64)] = None,
        controller: Annotated[str | None, Query(max_length=64)] = None,
        label: Annotated[str | None, Query(max_length=200, description="text in the label")] = None,
        since: Annotated[float | None, Query(ge=0, description="started at or after (Unix s)")] = None,
        until: Annotated[float | None, Query(ge=0, description="started before (Unix s)")] = None,
        sort: Annotated[
            str,
            Query(
                max_length=64,
                pattern=r"^[A-Za-z_][A-Za-z0-9_.]*$",
                description="started_at, ended_at, run_id, or a summary metric (e.g. rms_tracking_error_m)",
            ),
        ] = "started_at",
        order: Annotated[Literal["asc", "desc"], Query()] = "desc",
        limit: Annotated[
            int | None, Query(ge=1, le=MAX_PAGE, description="default: api.max_runs_listed")
        ] = None,
        offset: Annotated[
            int, Query(ge=0, le=MAX_OFFSET, description="skip this many; deeper pages go on with `after`")
        ] = 0,
        after: Annotated[
            int | None, Query(ge=1, description="the previous page's `next_after`: the runs past its last")
        ] = None,
    ) -> RunList:
        catalogue: Catalogue | None = getattr(request.app.state, "catalogue", None)
        page = limit or min(daemon.config.api.max_runs_listed, MAX_PAGE)
        wanted = RunFilter(
            rig=rig, user=user, status=status, kind=kind, controller=controller, label=label,
            since=since, until=until, sort=sort, descending=order == "desc", limit=page, offset=offset,
            after=after,
        )  # fmt: skip
        unavailable: str | None = None
        if catalogue is None:
            unavailable = getattr(request.app.state, "state_error", None) or "the daemon runs without one"
        else:
            try:
                docs = catalogue.query(wanted)
            except StateError as err:  # locked, damaged…: the list still answers, from memory
                log.error("GET /runs from the runs the daemon holds: %s", err)
                unavailable = str(err)
        if unavailable is not None:  # the runs the daemon holds (oldest first, as the row ids run)
            # no row ids to go on from: a page asked for `after` one is the end of the list
            held = [entry_for(r) for r in reversed(daemon.runs())]
            docs = [] if after is not None else select(held, wanted)
            return RunList(
                runs=[RunInfo.model_validate(d) for d in docs],
                next_offset=offset + len(docs) if len(docs) == page else None,
                catalogue_error=f"no run catalogue, the runs the daemon holds: {unavailable}",
            )
        runs = []
        last: int | None = None
        for doc in docs:  # what the daemon holds is newer than the catalogue (a run that just ended)
            last = int(doc.pop(CURSOR))
            try:
                runs.append(run_info(daemon.run(doc["run_id"])))
            except RunNotFound:
                runs.append(RunInfo.model_validate(doc))
        full = len(runs) == page
        return RunList(
            runs=runs,
            next_offset=offset + len(runs) if full and offset + len(runs) <= MAX_OFFSET else None,
            next_after=last if full else None,
        )

    @router.get(
        "/{run_id}",
        response_model=RunInfo,
        dependencies=[ReadAccess],
        responses={**_ERRORS, 404: {"model": ErrorBody}},
        summary="One run",
    )
    def get_run(daemon: DaemonDep, run_id: str) -> RunInfo:
        return run_info(daemon.run(run_id))

    @router.get(
        "/{run_id}/log",
        dependencies=[ReadAccess],
        response_class=StreamingResponse,
        responses={
            **_ERRORS,
            200: {"content": {"application/octet-stream": {}}, "description": "the run's MCAP log"},
            404: {"model": ErrorBody, "description": "no such run, or its log is not finished yet"},
        },
        summary="Download the run's MCAP log",
    )
    def get_log(daemon: DaemonDep, run_id: str) -> Response:
        record = daemon.run(run_id)
        state = record.log_state
        if state in ("pending", "missing") or record.log_path is None:
            raise HTTPException(
                status.HTTP_404_NOT_FOUND,
                detail=f"run {run_id} has no finished log (run {record.state.value}, log {state})",
            )
        # served from the descriptor opened here, never by path again: what was checked is what is sent
        try:
            fd = open_file(record.log_path, root=log_root(record.log_path, daemon.config.log.dir))
        except OSError as err:
            raise HTTPException(
                status.HTTP_404_NOT_FOUND, detail=f"run {run_id} has no readable log ({err})"
            ) from None
        headers = {
            "Content-Disposition": f"attachment; filename*=utf-8''{quote(record.log_path.name)}",
            "X-Labd-Log-State": state,  # truncated: `labd logs recover` rebuilds what survives
        }
        return fd_response(fd, media_type="application/octet-stream", headers=headers)

    @router.post(
        "/reindex",
        response_model=Reindexed,
        dependencies=[AdminAccess],
        responses={**_ERRORS, 503: {"model": ErrorBody, "description": "no state database"}},
        summary="Rebuild the run catalogue from the log folder",
    )
    def reindex(request: Request) -> Reindexed:
        sync = getattr(request.app.state, "catalogue_sync", None)
        if sync is None:
            reason = getattr(request.app.state, "state_error", None) or "the daemon runs without one"
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=f"no run catalogue: {reason}")
        count = sync.reindex()
        request.scope[AUDIT_DETAIL] = f"{count} runs indexed"
        return Reindexed(indexed=count)

    @router.post(
        "/{run_id}/stop",
        response_model=RunStopped,
        dependencies=[WriteAccess],
        responses={**_ERRORS, 404: {"model": ErrorBody}, 409: {"model": ErrorBody}},
        summary="Ramp the active run to 0 V and end it",
    )
    def stop_run(daemon: DaemonDep, run_id: str) -> RunStopped:
        record = daemon.stop(run_id)
        return RunStopped(run_id=record.run_id, state=record.state.value)

    return router, schema_defs


def _jsonable(value: Any) -> Any:
    """Summaries may hold numpy scalars or paths; the response must be plain JSON."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    item = getattr(value, "item", None)
    if callable(item):
        return _jsonable(item())
    return str(value)
