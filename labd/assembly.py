"""Building a run's parts from the config: the rig model, its tick schema, the pipeline, the true plant.

This is the one place that reads the whole :class:`~labd.config.LabConfig` and hands each part its own
section: the rig gets its plant, sensors and limits blocks, the law its ``[controller]`` block, the
observer its poles, the anti-stiction its block. The loop, replay and the studies all build through
here, so a run and its replay cannot be assembled differently.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controllers.antistiction import FrictionFeedForward
from controllers.base import ControlLayout
from controllers.pipeline import ControlPipeline
from labd.config import LabConfig
from logs.record import TickSchema
from rigs.base import RigModel, check_rig
from rigs.registry import rig_class
from rigs.schema import tick_schema

CONTROLLER_KINDS = ("dla", "linear", "lqr", "feedforward")


def rig_model(config: LabConfig) -> RigModel:
    """The rig as the controllers believe it (``[rig.plant]``), checked for consistency."""
    rig = rig_class(config.rig.model)(config.rig.plant)
    check_rig(rig)
    return rig


def true_plant(config: LabConfig) -> RigModel:
    """The simulator's true plant (``[sim.plant]``): the same rig model, its own parameters."""
    rig = rig_class(config.rig.model)(config.sim.plant)
    check_rig(rig)
    return rig


def sensors_section(config: LabConfig) -> Any:
    """The rig's sensors block (``[rig.encoders]`` for the carts, ``[rig.sensors]`` for the others)."""
    return getattr(config.rig, rig_class(config.rig.model).sensors_key)


def schema_for(config: LabConfig) -> TickSchema:
    """The tick layout of runs of the configured rig."""
    return tick_schema(rig_model(config))


def build_pipeline(
    config: LabConfig,
    *,
    controller: str | None = None,
    antistiction: bool | None = None,
    base_dir: Path | None = None,
) -> ControlPipeline:
    """Build and validate everything before anything runs (ConfigError / TrajectoryError)."""
    rig = rig_model(config)
    period_s = 1.0 / config.loop.rate_hz
    kind = controller if controller is not None else config.controller.kind
    trajectory = rig.trajectory(
        config.trajectory, config.rig.limits, config.safety.max_volts, base_dir, config.loop.duration_s
    )
    law = rig.build_law(kind, config.controller, period_s, trajectory)
    observer = rig.build_observer_kind(config.observer, sensors_section(config), period_s)
    use_ff = config.antistiction.enabled if antistiction is None else antistiction
    ff = FrictionFeedForward(config.antistiction, rig.input_gain) if use_ff else None
    return ControlPipeline(
        layout=ControlLayout(rig.n, rig.m),
        law=law,
        observer=observer,
        trajectory=trajectory,
        specified=rig.specified_indices,
        positions=rig.measurement(sensors_section(config)),
        n_sensors=len(rig.sensors),
        period_s=period_s,
        feedforward=ff,
        use_estimated_positions=config.observer.use_estimated_positions,
        runaway_limit=config.controller.runaway_factor * config.safety.max_volts,
        runaway_ticks=int(config.controller.runaway_s * config.loop.rate_hz),
    )


def live_fields_for(config: LabConfig) -> tuple[str, ...]:
    """The live-stream fields of the configured rig (see ``labd.loop.live_fields``)."""
    from labd.loop import live_fields

    rig = rig_model(config)
    return live_fields(tick_schema(rig), ControlLayout(rig.n, rig.m))
