"""The ``trajectory`` run kind of ``POST /runs``: closed-loop tracking of the rig's desired trajectory."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from controllers import registry
from controllers.config import MAX_TABLE_ROWS
from labd.api.trajectory_table import TABLE_NAME, check_rows, read_named_table
from labd.config import TrajectoryConfig
from labd.core.errors import ConfigError
from labd.core.section import MAX_RUN_S
from labd.runkinds.registry import RunContext, RunRequestBase, register_run_kind
from labd.runs import RunSpec, resolve_run

OverrideValue = float | int | bool | str | list[float] | list[list[float]]


#: config fields a request does not take as they are: a path (never from a client), and the table,
#: which comes as ``points`` or ``table`` below
_NOT_FROM_REQUESTS = frozenset({"csv_path", "points"})

TableValue = Annotated[float, Field(ge=-MAX_RUN_S, le=MAX_RUN_S)]
TablePoint = Annotated[list[TableValue], Field(min_length=2, max_length=2)]  # [t_s, x_m]


def _partial(model: type[BaseModel], name: str) -> type[BaseModel]:
    """A request model with every field of a config section optional (None = the daemon's value)."""
    fields: dict[str, Any] = {}
    for key, info in model.model_fields.items():
        if key in _NOT_FROM_REQUESTS:
            continue
        annotation: Any = Annotated[info.annotation, *info.metadata] if info.metadata else info.annotation
        fields[key] = (annotation | None, Field(None, description=info.description, alias=info.alias))
    fields["points"] = (
        list[TablePoint] | None,
        Field(
            None,
            min_length=2,
            max_length=MAX_TABLE_ROWS,
            description="kind 'csv': the table as data, rows of [t_s, x_m] (<= api.max_trajectory_points)",
        ),
    )
    fields["table"] = (
        str | None,
        Field(
            None,
            pattern=TABLE_NAME.pattern,
            description="kind 'csv': the name of a table NAME.csv in the daemon's api.trajectory_dir",
        ),
    )
    return create_model(
        name,
        __config__=ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, populate_by_name=True),
        __doc__=f"Any subset of the [{name}] config block; omitted fields keep the daemon's values.",
        **fields,
    )


TrajectoryFields = _partial(TrajectoryConfig, "TrajectoryFields")


class TrajectoryRunRequest(RunRequestBase):
    """Track the rig's desired trajectory with the configured (or named) control law."""

    kind: Literal["trajectory"]
    trajectory: TrajectoryFields | None = Field(  # type: ignore[valid-type]
        None, description="desired trajectory; omitted fields keep the daemon's [trajectory] values"
    )
    duration_s: float | None = Field(None, gt=0, le=24 * 3600, description="s (default: loop.duration_s)")
    rate_hz: float | None = Field(
        None, gt=0, description="Hz (default: loop.rate_hz); at most what the backend can pace"
    )
    controller: str | None = Field(
        None,
        max_length=48,
        description="control law: a built-in or an installed plugin, by name (GET /controllers)",
    )
    antistiction: bool | None = Field(None, description="friction feed-forward on/off")
    overrides: dict[str, OverrideValue] = Field(
        default_factory=dict,
        description='{"section.key": value} for controller, observer, antistiction, trajectory',
    )
    realtime: bool = Field(True, description="pace by the host clock (False: as fast as the simulator can)")
    label: str = Field("", max_length=200, description="free text stored with the run")


def trajectory_to_spec(request: TrajectoryRunRequest, ctx: RunContext) -> RunSpec:
    """Validate against the daemon's config and the controllers, and make the RunSpec."""
    overrides: dict[str, Any] = dict(request.overrides)
    limit = ctx.config.api.max_trajectory_points
    if isinstance(overrides.get("trajectory.points"), list):
        check_rows(overrides["trajectory.points"], limit, field="overrides.trajectory.points")
    if request.trajectory is not None:
        fields = request.trajectory.model_dump(exclude_none=True)
        table, points = fields.pop("table", None), fields.pop("points", None)
        if table is not None and points is not None:
            raise ConfigError("trajectory: give points or table, not both")
        if table is not None:
            points = read_named_table(Path(ctx.config.api.trajectory_dir), table, limit)
        if points is not None:
            check_rows(points, limit)
            fields["points"] = points
            fields.setdefault("kind", "csv")
        for key, value in fields.items():
            overrides[f"trajectory.{key}"] = value
    ctx.config_with(overrides)  # names the bad key (overrides.section.key) before anything else
    if request.rate_hz is not None:
        ctx.check_rate(request.rate_hz)
    else:
        ctx.check_rate(ctx.config.loop.rate_hz, field="loop.rate_hz")
    spec = RunSpec(
        kind="trajectory",
        duration_s=request.duration_s,
        rate_hz=request.rate_hz,
        controller=request.controller,
        antistiction=request.antistiction,
        overrides=[f"{key}={json.dumps(value)}" for key, value in overrides.items()],
        realtime=request.realtime,
        label=request.label,
    )
    if request.controller is not None:
        registry.check_installed(request.controller, "controller")
    resolved = resolve_run(ctx.config, spec)
    # an override may name the law too: by name, installed, never a file
    registry.check_installed(resolved.config.controller.kind, "overrides.controller.kind")
    _check_controllers(resolved.config)
    return spec


def _check_controllers(config: Any) -> None:
    """Ask the controllers to validate the whole pipeline (trajectory within travel, gains …)."""
    from labd.assembly import build_pipeline

    try:
        build_pipeline(config)
    except ConfigError:
        raise
    except (ValueError, ArithmeticError) as err:  # a LabError subclass is expected; keep it a 422
        raise ConfigError(f"controller: {err}") from err


register_run_kind(
    TrajectoryRunRequest,
    trajectory_to_spec,
    open_loop=False,
    balancing=True,
    description="closed-loop tracking",
)
