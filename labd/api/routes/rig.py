"""``/rig``, ``/controllers``, ``/health`` and ``/metrics``: what the rig is doing, which laws it can
run, whether the daemon is well, numbers."""

from __future__ import annotations

import math
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse
from pydantic import BaseModel, Field

from controllers import registry
from labd.api.deps import DaemonDep, ReadAccess
from labd.api.history import format_fault
from labd.api.metrics import CONTENT_TYPE, render_metrics
from labd.api.schemas import ErrorBody, Health, LatenessInfo, RigInfo, StateHealth
from labd.dashboard.scope import rig_model, scope_info
from labd.state.recovery import Recovery

router = APIRouter(tags=["rig"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "no bearer token (unless api.public_read)"},
    403: {"model": ErrorBody, "description": "a wrong key, or a role too low (the role needed is named)"},
}


def _f(value: Any) -> float:
    v = float(value)
    return v if math.isfinite(v) else 0.0


@router.get("/rig", response_model=RigInfo, dependencies=[ReadAccess], responses=_ERRORS, summary="The rig")
def rig_info(daemon: DaemonDep) -> RigInfo:
    """Backend, lifecycle, armed, the latest sample in SI units, latched faults, loop lateness."""
    status = daemon.status()
    faults = daemon.fault_dicts()
    info = daemon.rig.backend_info
    sample = status.sample
    latest = {k: _f(v) for k, v in sample.items() if isinstance(v, (int, float))} if sample else None
    lat = status.lateness
    return RigInfo(
        backend=status.backend,
        clock=str(info.get("clock", "unknown")),
        lifecycle=status.lifecycle,
        armed=status.armed,
        loop_alive=status.alive,
        loop_pid=status.pid,
        run_state=status.run_state.value,
        active_run=status.run_id,
        fault_latched=bool(faults),
        faults=[format_fault(f) for f in faults],
        latest=latest,
        ticks=status.ticks,
        lateness=LatenessInfo(
            last_us=_f(lat.get("last_us", 0.0)),
            max_us=_f(lat.get("max_us", 0.0)),
            late_ticks=int(lat.get("late_ticks", 0)),
            p50_us=lat.get("p50_us"),
            p99_us=lat.get("p99_us"),
        ),
        max_rate_hz=_f(info.get("max_rate_hz", 0.0)),
        model=rig_model(daemon.config, daemon.rig.live_fields),
        scope=scope_info(daemon.config),
    )


@router.get("/health", response_model=Health, summary="Liveness of the daemon and its loop process")
def health(daemon: DaemonDep, request: Request) -> Health:
    """Always open (no token): ``ok`` while the loop process is alive, no fault is latched and the state
    database opened as it was left (``state_database`` says what was wrong with it)."""
    rig = daemon.rig
    alive = rig.alive
    latched = bool(daemon.faults())
    state = _state_health(request)
    return Health(
        status="ok" if alive and not latched and state.ok else "degraded",
        loop_alive=alive,
        fault_latched=latched,
        uptime_s=daemon.uptime_s,
        version=daemon.version,
        state_database=state,
    )


def _state_health(request: Request) -> StateHealth:
    error: str | None = getattr(request.app.state, "state_error", None)
    recovery: Recovery | None = getattr(request.app.state, "recovery", None)
    if recovery is None:
        return StateHealth(ok=error is None, error=error)
    return StateHealth(
        ok=False,
        error=error,
        recovered_from=str(recovery.moved_to),
        users_recreated=recovery.users_recreated,
        lost=list(recovery.lost),
    )


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    dependencies=[ReadAccess],
    responses={**_ERRORS, 200: {"content": {CONTENT_TYPE: {}}, "description": "Prometheus text format"}},
    summary="Prometheus metrics",
)
def metrics(daemon: DaemonDep) -> PlainTextResponse:
    return PlainTextResponse(render_metrics(daemon), media_type=CONTENT_TYPE)


class ControllerEntryOut(BaseModel):
    name: str = Field(description="what POST /runs takes as controller")
    origin: str = Field(description="built-in, or the installed plugin's entry point and distribution")
    title: str
    builtin: bool


@router.get(
    "/controllers",
    response_model=list[ControllerEntryOut],
    dependencies=[ReadAccess],
    responses=_ERRORS,
    summary="The controllers a run may name: the built-ins and the installed plugins",
)
def controllers() -> list[ControllerEntryOut]:
    """By name only: a client never names code (a path or a module string is a 422 in POST /runs)."""
    return [
        ControllerEntryOut(name=e.name, origin=e.origin, title=e.title, builtin=e.builtin)
        for e in registry.entries()
        if e.builtin or not e.origin.startswith("file ")
    ]
