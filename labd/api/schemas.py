"""Response bodies of the REST API (request bodies live with their run kinds in ``run_kinds``)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from labd.dashboard.scope import ScopeInfo

RunStateName = Literal["idle", "starting", "running", "stopping", "done", "failed", "aborted"]


class RunCreated(BaseModel):
    run_id: str = Field(description="id of the new run; use it with /runs/{run_id}")
    state: RunStateName
    links: dict[str, str] = Field(description="where to look next: the run, its log, the live stream")


class RunInfo(BaseModel):
    run_id: str
    kind: str
    state: RunStateName
    created_at: float = Field(description="Unix time (s) the request was accepted")
    ended_at: float | None = Field(None, description="Unix time (s) the run ended")
    duration_s: float = Field(description="requested duration (s)")
    rate_hz: float = Field(description="loop rate (Hz)")
    log_available: bool = Field(
        description="the log is complete (every tick, summary, index) and GET /runs/{run_id}/log returns it"
    )
    log_state: Literal["complete", "recovered", "truncated", "missing", "pending"] = Field(
        description="complete | recovered (rebuilt by `labd logs recover`) | truncated (the writer failed "
        "or died; GET …/log still returns what is on disk) | missing | pending (run not ended)"
    )
    error: str | None = Field(None, description="why the run failed or was aborted")
    summary: dict[str, Any] = Field(default_factory=dict, description="the run's summary once it ended")
    request: dict[str, Any] = Field(default_factory=dict, description="the request body as accepted")
    analysis: dict[str, Any] | None = Field(
        None,
        description="what the run kind computed from the finished log (e.g. a system-identification fit)",
    )
    analysis_pending: bool = Field(False, description="the analysis is still being computed")
    started_by: str | None = Field(None, description="the user who started it (None: logged before users)")


class RunList(BaseModel):
    runs: list[RunInfo] = Field(description="in the order asked for (newest first by default)")
    next_offset: int | None = Field(
        None, description="the offset of the next page; None: this was the last (or past the deepest offset)"
    )
    next_after: int | None = Field(
        None, description="`after` of the next page (as fast as the first, at any depth); None: the last"
    )
    catalogue_error: str | None = Field(
        None, description="set when the catalogue cannot be read: the list is of the runs the daemon holds"
    )


class Reindexed(BaseModel):
    indexed: int = Field(description="runs in the catalogue, rebuilt from the log folder")


class RunStopped(BaseModel):
    run_id: str
    state: RunStateName


class LatenessInfo(BaseModel):
    last_us: float
    max_us: float
    late_ticks: int
    p50_us: float | None
    p99_us: float | None


class RigInfo(BaseModel):
    backend: str
    clock: str = Field(description="what paces the samples: simulated | host | daq")
    lifecycle: str = Field(description="the rig process: starting | ready | running | dead | closed")
    armed: bool
    loop_alive: bool
    loop_pid: int | None
    run_state: RunStateName
    active_run: str | None
    fault_latched: bool
    faults: list[str] = Field(description="latched faults, oldest first; POST /reset clears them")
    latest: dict[str, float] | None = Field(
        None, description="the latest tick's live fields in SI units (t_s, x_m, x_d_m … for the cart)"
    )
    ticks: int = Field(description="ticks of the current (or last) run")
    lateness: LatenessInfo = Field(description="loop lateness of the current (or last) run")
    max_rate_hz: float
    model: dict[str, Any] = Field(
        default_factory=dict,
        description="the rig model (`labd rigs show`): axes, inputs, sensors, parameters with units and "
        "sources, the parameter sets in use, the live fields and the rig's plot panels",
    )
    scope: ScopeInfo | None = Field(None, description="what the live scope plots (GET /live's fields)")


class StateHealth(BaseModel):
    """The state database as the daemon found it at start-up."""

    ok: bool = Field(description="opened, and not replaced at start-up")
    error: str | None = Field(None, description="why it could not be opened (the daemon runs without it)")
    recovered_from: str | None = Field(
        None, description="a damaged file moved aside at start-up (a new one was started)"
    )
    users_recreated: bool = Field(
        False, description="the users could not be kept: an admin must add them again (token file key only)"
    )
    lost: list[str] = Field(default_factory=list, description="what the damaged file held that is gone")


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    loop_alive: bool
    fault_latched: bool
    uptime_s: float
    version: str
    state_database: StateHealth


class Ack(BaseModel):
    ok: bool
    message: str
    faults: list[str] = Field(default_factory=list)


class EstopAck(Ack):
    zero_volts_confirmed: bool = Field(description="the loop confirmed 0 V is written (or already was)")
    latency_ms: float | None = Field(None, description="request received → 0 V written (ms)")
    zero_volts_monotonic_ns: int | None = Field(
        None, description="CLOCK_MONOTONIC (ns) of the 0 V write, comparable with a client on this host"
    )


class ErrorBody(BaseModel):
    """Every 4xx answer: a one-line ``message`` plus ``detail`` (FastAPI's list for 422)."""

    message: str
    detail: Any = None


RoleName = Literal["viewer", "operator", "admin"]


class WhoAmI(BaseModel):
    name: str = Field(description="the signed-in user (`token-file` for the token file's key)")
    role: RoleName


class UserInfo(BaseModel):
    name: str
    role: RoleName
    created_at: float = Field(description="Unix time (s) the user was added")
    key_set_at: float = Field(description="Unix time (s) the current key was made")
    disabled: bool
    disabled_at: float | None = None


class UserList(BaseModel):
    users: list[UserInfo]


class NewKey(BaseModel):
    user: UserInfo
    key: str = Field(description="the user's API key: shown this once, stored only as a scrypt hash")


class AuditEntryInfo(BaseModel):
    id: int
    at: float = Field(description="Unix time (s) the request was answered")
    user: str = Field(description="who asked (`-`: nobody signed in)")
    address: str = Field(description="the client's address")
    action: str = Field(description="method and path")
    status: int = Field(description="the HTTP status of the answer")
    outcome: Literal["ok", "denied", "refused", "error"]
    detail: str = Field(description="what the request did, or the error's message")


class AuditList(BaseModel):
    entries: list[AuditEntryInfo]
