"""The ``sysid_step`` and ``friction_ramp`` run kinds of ``POST /runs``, and the fit after such a run.

Registered with :func:`labd.api.run_kinds.register_run_kind` when this module is imported (it is listed
in ``RUN_KIND_MODULES``), with :func:`fit_after_run` as the kind's ``after_run``: when a run of either
kind has ended ``done`` the daemon fits its log and writes a parameter set exactly as
``labd sysid step|friction`` does; the summary (or the reason the fit failed) is the run's ``analysis``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from labd.api.run_kinds import RunContext, RunRequestBase, register_run_kind
from labd.config import LabConfig
from labd.errors import ConfigError, FitError
from labd.runs import RunSpec, resolve_run
from sysid.acquire import build_spec
from sysid.data import FRICTION_KIND, STEP_KIND, OnBlocksData
from sysid.design import FrictionTestDesign, StepTestDesign, daq_limit_v
from sysid.identify import identify_drive, identify_friction


class StepRunRequest(RunRequestBase):
    """Voltage steps with the cart on blocks (thesis (5.27)–(5.28)); fitted when the run ends."""

    kind: Literal["sysid_step"]
    volts: list[float] | None = Field(
        None, min_length=1, max_length=32, description="step voltages, DAQ volts (default: sysid.step.volts)"
    )
    directions: Literal["both", "forward", "backward"] | None = Field(
        None, description="each step forward, backward or both (default: sysid.step.directions)"
    )
    duration_each_s: float | None = Field(None, gt=0, le=600, description="s per step")
    rest_s: float | None = Field(None, gt=0, le=600, description="s at 0 V after each step")
    repeat: int | None = Field(None, ge=1, le=50, description="times the series runs")
    rate_hz: float | None = Field(None, gt=0, le=20000, description="Hz (default: loop.rate_hz)")
    on_blocks: bool = Field(
        False, description="confirm the pendulum is locked and the cart on blocks (required on a real rig)"
    )
    label: str = Field("", max_length=200, description="free text stored with the run")


class FrictionRunRequest(RunRequestBase):
    """Slow voltage ramps each way with the cart on blocks: breakaway and sliding friction."""

    kind: Literal["friction_ramp"]
    peak_volts: float | None = Field(None, gt=0, description="DAQ volts at each ramp's top")
    ramp_s: float | None = Field(None, gt=0, le=600, description="s from 0 V to the peak")
    repeat: int | None = Field(None, ge=1, le=50, description="ramps per direction")
    rate_hz: float | None = Field(None, gt=0, le=20000, description="Hz (default: loop.rate_hz)")
    on_blocks: bool = Field(
        False, description="confirm the pendulum is locked and the cart on blocks (required on a real rig)"
    )
    label: str = Field("", max_length=200, description="free text stored with the run")


def _check_on_blocks(ctx: RunContext, confirmed: bool) -> None:
    if not ctx.supports_on_blocks:
        raise ConfigError(f"on_blocks: backend {ctx.backend!r} cannot do on-blocks runs")
    if ctx.backend != "sim" and not confirmed:
        raise ConfigError(
            f"on_blocks: backend {ctx.backend!r} drives a real rig: lock the pendulum, put the cart on its "
            f"blocks and send on_blocks: true"
        )


def _finish(
    ctx: RunContext, design: StepTestDesign | FrictionTestDesign, rate_hz: float | None, label: str
) -> RunSpec:
    design.validate(daq_limit_v(ctx.config, ctx.backend))
    ctx.check_rate(rate_hz if rate_hz is not None else ctx.config.loop.rate_hz)
    spec = build_spec(design, label=label, rate_hz=rate_hz)
    resolve_run(ctx.config, spec)
    return spec


def step_to_spec(request: StepRunRequest, ctx: RunContext) -> RunSpec:
    _check_on_blocks(ctx, request.on_blocks)
    design = StepTestDesign.from_config(
        ctx.config.sysid.step,
        volts=request.volts,
        duration_each_s=request.duration_each_s,
        rest_s=request.rest_s,
        repeat=request.repeat,
        directions=request.directions,
    )
    return _finish(ctx, design, request.rate_hz, request.label or "POST /runs sysid_step")


def friction_to_spec(request: FrictionRunRequest, ctx: RunContext) -> RunSpec:
    _check_on_blocks(ctx, request.on_blocks)
    design = FrictionTestDesign.from_config(
        ctx.config.sysid.friction, peak_volts=request.peak_volts, ramp_s=request.ramp_s, repeat=request.repeat
    )
    return _finish(ctx, design, request.rate_hz, request.label or "POST /runs friction_ramp")


def fit_after_run(config: LabConfig, kind: str, log_path: Path) -> dict[str, Any]:
    """Fit a finished identification run and write its parameter set (in the daemon's ``params.dir``).

    Returns the summary (the same keys as ``labd sysid step --json``) or ``{"fit_error": why}``; a
    failed fit writes no set. Plots go beside the log.
    """
    if kind not in (STEP_KIND, FRICTION_KIND):
        return {}
    plots = log_path.with_name(f"{log_path.stem}-plots") if config.sysid.plots else None
    try:
        data = OnBlocksData.from_log(log_path)
        identify = identify_drive if kind == STEP_KIND else identify_friction
        ident = identify([data], params_dir=Path(config.params.dir), plots_dir=plots)
    except FitError as err:
        return {"fit_error": f"{err} — no parameter set was written"}
    return ident.summary


register_run_kind(StepRunRequest, step_to_spec, after_run=fit_after_run)
register_run_kind(FrictionRunRequest, friction_to_spec, after_run=fit_after_run)
