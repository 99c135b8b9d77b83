"""The identification run kinds ``sysid_step`` and ``friction_ramp``: planned, run and fitted.

Each test is one logged, open-loop run through the normal loop, on blocks. The checks here run before
anything moves: the backend must be able to do on-blocks runs, a real rig needs the operator's
explicit on-blocks confirmation, and the profile must be inside the DAQ range. ``labd sysid step|friction``
plans a test (:func:`plan_test`) and runs it in a :class:`~labd.loopproc.LoopProcess` (:func:`run_test`);
``POST /runs`` takes the request bodies below. When a run of either kind has ended ``done`` the daemon
fits its log and writes a parameter set exactly as ``labd sysid step|friction`` does
(:func:`fit_after_run`); the summary (or the reason the fit failed) is the run's ``analysis``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from controllers.profile import VoltageProfile
from labd.config import LabConfig, validate_config
from labd.core.errors import ConfigError, FitError, HardwareError, LabTimeoutError
from labd.runkinds.registry import RunContext, RunRequestBase, register_run_kind
from labd.runs import RunResult, RunSpec, RunState, resolve_run
from sysid.data import FRICTION_KIND, STEP_KIND, OnBlocksData
from sysid.design import FrictionTestDesign, Segment, StepTestDesign, daq_limit_v

#: progress callback: (t_s into the run, run duration_s, live tick dict)
Progress = Callable[[float, float, dict[str, Any]], None]


@dataclass(frozen=True)
class TestPlan:
    """A validated identification run: what to submit, and why it is safe to."""

    kind: str  # sysid_step | friction_ramp
    spec: RunSpec
    backend: str
    duration_s: float
    design: dict[str, Any]


def check_backend(config: LabConfig, backend: str | None, *, on_blocks_confirmed: bool) -> str:
    """The backend name, once it is known to do on-blocks runs and (on a real rig) the cart is on blocks."""
    from hw.registry import backend_class

    name = backend or config.backend
    cls = backend_class(name)
    if not cls.supports_on_blocks:
        raise ConfigError(
            f"backend {name!r} cannot do on-blocks runs: system identification needs the cart on blocks"
        )
    if name != "sim" and not on_blocks_confirmed:
        raise ConfigError(
            f"backend {name!r} drives a real rig: lock the pendulum, lift the cart onto its blocks and "
            f"confirm with --on-blocks (the simulator switches itself to on-blocks mode)"
        )
    return name


def plan_test(
    config: LabConfig,
    design: StepTestDesign | FrictionTestDesign,
    *,
    backend: str | None = None,
    on_blocks_confirmed: bool = False,
    out: Path | None = None,
    label: str = "",
) -> TestPlan:
    """Validate a design against the config and backend and build its run (nothing moves yet)."""
    name = check_backend(config, backend, on_blocks_confirmed=on_blocks_confirmed)
    design.validate(daq_limit_v(config.safety.max_volts, config.sim.daq if name == "sim" else None))
    spec = build_spec(design, out=out, label=label)
    resolved = resolve_run(config, spec)  # raises ConfigError naming the field, before anything moves
    return TestPlan(spec.kind, spec, name, resolved.duration_s, design.as_dict())


def build_spec(
    design: StepTestDesign | FrictionTestDesign,
    *,
    out: Path | None = None,
    label: str = "",
    rate_hz: float | None = None,
) -> RunSpec:
    """The open-loop, on-blocks run of a (validated) design."""
    kind = STEP_KIND if isinstance(design, StepTestDesign) else FRICTION_KIND
    segments: list[Segment] = design.segments()
    return RunSpec(
        kind=kind,
        rate_hz=rate_hz,
        on_blocks=True,
        profile=VoltageProfile.from_segments(segments),
        out=out,
        label=label or f"labd sysid {'step' if kind == STEP_KIND else 'friction'}",
        metadata={"sysid_design": design.as_dict()},
    )


def run_test(
    config: LabConfig,
    plan: TestPlan,
    *,
    progress: Progress | None = None,
    poll_s: float = 0.2,
    start_timeout_s: float = 120.0,
) -> RunResult:
    """Run the plan in the loop's own process and wait for its log; raises unless the run completed."""
    from labd.loopproc import LoopProcess

    rig = LoopProcess(config, plan.backend)
    try:
        rig.start(timeout=start_timeout_s)
        run_id = rig.submit(plan.spec)
        # simulated time may run many times faster than real time; real rigs take duration_s
        deadline = time.monotonic() + max(60.0, 3.0 * plan.duration_s + 60.0)
        while True:
            try:
                result = rig.wait(run_id, timeout=poll_s)
                break
            except LabTimeoutError:
                if progress is not None:
                    live = rig.live()
                    progress(float(live.get("t_s", 0.0) or 0.0), plan.duration_s, live)
                if time.monotonic() > deadline:
                    rig.stop_run(run_id)
                    raise LabTimeoutError(f"run {run_id} did not end in time; stopped") from None
        if progress is not None:
            progress(plan.duration_s, plan.duration_s, rig.live())
    finally:
        rig.close()
    if result.state is not RunState.DONE or result.log_path is None:
        faults = result.summary.get("faults") if isinstance(result.summary, dict) else None
        raise HardwareError(
            f"{plan.kind} run {result.run_id} ended {result.state.value}"
            + (f": {faults}" if faults else "")
            + (f"; its log is {result.log_path}" if result.log_path else "")
            + " — nothing was fitted"
        )
    return result


# --- POST /runs ---------------------------------------------------------------------------------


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
    sim_daq = ctx.config.sim.daq if ctx.backend == "sim" else None
    design.validate(daq_limit_v(ctx.config.safety.max_volts, sim_daq))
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
    from sysid.identify import identify_drive, identify_friction  # the fits (scipy) only when needed

    plots = log_path.with_name(f"{log_path.stem}-plots") if config.sysid.plots else None
    try:
        data = OnBlocksData.from_log(log_path, validate_config)
        identify = identify_drive if kind == STEP_KIND else identify_friction
        ident = identify([data], params_dir=Path(config.params.dir), plots_dir=plots)
    except FitError as err:
        return {"fit_error": f"{err} — no parameter set was written"}
    return ident.summary


register_run_kind(
    StepRunRequest,
    step_to_spec,
    open_loop=True,
    balancing=False,
    after_run=fit_after_run,
    description="voltage steps on blocks (5.27)",
)
register_run_kind(
    FrictionRunRequest,
    friction_to_spec,
    open_loop=True,
    balancing=False,
    after_run=fit_after_run,
    description="slow voltage ramps on blocks",
)
