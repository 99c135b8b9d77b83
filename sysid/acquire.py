"""Running identification tests through the normal loop: one logged, open-loop run per test.

The checks here run before anything moves: the backend must be able to do on-blocks runs, a real rig
needs the operator's explicit on-blocks confirmation, and the profile must be inside the DAQ range.
The run itself is an ordinary :class:`labd.runs.RunSpec` executed by :class:`labd.rig.RigProcess`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from labd.config import LabConfig
from labd.errors import ConfigError, HardwareError, LabTimeoutError
from labd.runs import RunResult, RunSpec, RunState, VoltageProfile, resolve_run
from sysid.data import FRICTION_KIND, STEP_KIND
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
    design.validate(daq_limit_v(config, name))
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
    """Run the plan in the rig's loop process and wait for its log; raises unless the run completed."""
    from labd.rig import RigProcess

    rig = RigProcess(config, plan.backend)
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
