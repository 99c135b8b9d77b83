"""Building a run's parts from the config: the rig model, its tick schema, the pipeline, the true plant.

This is the one place that reads the whole :class:`~labd.config.LabConfig` and hands each part its own
section: the rig gets its plant, sensors and limits blocks, the law its ``[controller]`` block, the
observer its block (Luenberger poles, or the disturbance observer's noise), the anti-stiction its
block. The loop, replay and the studies all build through here, so a run and its replay cannot be
assembled differently.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from controllers import registry
from controllers.antistiction import FrictionFeedForward
from controllers.base import ControlLayout, Controller
from controllers.integral import IntegralAction, integral_fields
from controllers.isolation import IsolatedLaw
from controllers.laws import LAWS, OBSERVERS
from controllers.linear import holding_gain
from controllers.pipeline import ControlPipeline, Observer
from controllers.plugin import AxisInfo, InputInfo, PluginLaw, RigInfo
from controllers.simplex import Limit, SimplexSupervisor, lqr_certificate, supervisor_fields
from labd.config import LabConfig, plugin_params
from labd.core.errors import ConfigError
from logs.record import TickSchema
from rigs.base import RigModel, check_rig
from rigs.registry import rig_class
from rigs.schema import observer_fields, sim_fields, tick_schema

#: a log's run-metadata key saying its observer started at the run's rates (:func:`observer_start_rates`);
#: a log without it was written when observers started at rest, and its rerun starts them there
OBSERVER_START = "observer_start"
#: beside it: which observers ran compiled (the EKF's compiled tick rounds apart from the numpy one by
#: ~1e-12); a log without it ran the numpy EKF, and its rerun does the same
OBSERVER_KERNELS = "observer_kernels"
#: beside it: the pipeline's design products (controllers.design, exact) and the machine that computed
#: them (labd.fingerprint); a rerun builds from the former, and says whether this machine matches the latter
DESIGN = "design"
MACHINE = "machine"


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


def build_law(
    rig: RigModel, kind: str, controller: Any, period_s: float, trajectory: Any = None
) -> Controller:
    """The built-in law ``kind`` for ``rig``: the rig's own builder (``rig.laws``) or the generic one
    (:data:`controllers.laws.LAWS`), from the ``[controller]`` block."""
    build = rig.laws.get(kind) or (LAWS.get(kind) if kind in rig.controllers else None)
    if build is None:
        raise ConfigError(
            f"controller.kind: unknown controller {kind!r} for rig {rig.name}: choose one of "
            f"{', '.join(rig.controllers)}"
        )
    return build(rig, controller, period_s, trajectory)


def build_observer_for(rig: RigModel, settings: Any, sensors: Any, period_s: float) -> Observer:
    """The observer ``settings.kind`` names for ``rig`` (the ``[observer]`` block): the rig's own builder
    (``rig.observers``) or the generic one (:data:`controllers.laws.OBSERVERS`)."""
    build = rig.observers.get(settings.kind) or OBSERVERS[settings.kind]
    return build(rig, settings, rig.sensor_scales(sensors), period_s)


def sensors_section(config: LabConfig) -> Any:
    """The rig's sensors block (``[rig.encoders]`` for the carts, ``[rig.sensors]`` for the others)."""
    return getattr(config.rig, rig_class(config.rig.model).sensors_key)


def control_extras(rig: RigModel, config: LabConfig) -> tuple[str, ...]:
    """The fields the configured law adds to the control block: z_I per specified axis when the DLA's
    integral action is on (whatever law a run picks, so a config has one layout)."""
    if not config.controller.dla.integral_gain_per_s > 0:
        return ()
    axes = {a.name: a for a in rig.axes}
    return integral_fields([(name, axes[name].unit) for name in rig.specified])


def supervised(config: LabConfig, kind: str | None = None) -> bool:
    """Whether the runtime-assurance supervisor sits over the law (``supervisor.enabled``; auto: plugins)."""
    on = config.supervisor.enabled
    if on == "auto":
        return not registry.is_builtin(kind if kind is not None else config.controller.kind)
    return bool(on)


def extra_fields(rig: RigModel, config: LabConfig, kind: str | None = None) -> tuple[str, ...]:
    """The control block's configured extra fields, after the rig's own (``rig.extra_fields``): the
    observer's (d̂ per input), then the law's (z_I), then the supervisor's (mode, reason, ratio, the
    candidate's answer) when it is on."""
    sup = supervisor_fields([u.name for u in rig.inputs]) if supervised(config, kind) else ()
    return (*observer_fields(rig, config.observer.kind), *control_extras(rig, config), *sup)


def rig_info(rig: RigModel, config: LabConfig, period_s: float) -> RigInfo:
    """What a plugin is told about the rig: axes with their safety limits, inputs with the clamp."""
    limits = {s.axis: s.limit for s in rig.safety_limits(config.safety, balancing=True)}
    a, b = rig.linearized()
    return RigInfo(
        name=rig.name,
        axes=tuple(AxisInfo(x.name, x.unit, x.actuated, limits.get(x.name)) for x in rig.axes),
        inputs=tuple(InputInfo(u.name, u.unit, config.safety.max_volts) for u in rig.inputs),
        specified=tuple(rig.specified_indices),
        period_s=period_s,
        a=np.asarray(a, dtype=float),
        b=np.asarray(b, dtype=float),
    )


def build_plugin(config: LabConfig, rig: RigModel, kind: str, period_s: float) -> Controller:
    """The plugin ``kind`` with its validated ``[controller.<name>]`` parameters, told the rig; in a
    process of its own with ``supervisor.isolation = "process"`` (built here once all the same, so a
    plugin that refuses the rig or its parameters does so before anything runs)."""
    cls = registry.plugin_class(kind)
    if cls.rigs and rig.name not in cls.rigs:
        raise ConfigError(
            f"controller.kind: plugin {cls.name} is written for rig {', '.join(cls.rigs)}, not {rig.name}"
        )
    info = rig_info(rig, config, period_s)
    try:
        plugin = cls(info, plugin_params(config.controller, cls))
    except Exception as err:  # a plugin's constructor may raise anything: one line, before anything moves
        raise ConfigError(
            f"controller.{cls.name}: plugin {cls.name} refused the rig or its parameters: {err}"
        ) from err
    if config.supervisor.isolation == "process":
        params = (config.controller.__pydantic_extra__ or {}).get(cls.name, {})
        deadline = config.supervisor.deadline_fraction * period_s
        sup = config.supervisor
        return IsolatedLaw(kind, info, params, deadline, cls.name, sup.memory_limit_mb, sup.spin_us)
    return PluginLaw(plugin)


def certificate_limits(rig: RigModel, config: LabConfig, trajectory: Any) -> list[Limit]:
    """The certificate's state rows |e_i| ≤ h_i: each axis's safety limit, less the largest |q_d| of a
    specified axis over the run (the set is one of tracking errors about the reference)."""
    n = rig.n
    reach = [0.0] * n
    for pos in _reference(config, trajectory):
        for j, i in enumerate(rig.specified_indices):
            reach[i] = max(reach[i], abs(float(pos[j])))
    out: list[Limit] = []
    for s in rig.safety_limits(config.safety, balancing=True):
        i = rig.axis_index(s.axis)
        a = np.zeros(2 * n)
        a[i] = 1.0
        out.append(Limit(f"{s.axis} ({s.kind})", a, s.limit - reach[i]))
    return out


def _reference(config: LabConfig, trajectory: Any) -> list[list[float]]:
    """The specified axes' desired positions at 401 instants over the run."""
    times = np.linspace(0.0, config.loop.duration_s, 401)
    return [[float(v) for v in trajectory.sample(float(t))[0]] for t in times]


def holding_reach(rig: RigModel, config: LabConfig, trajectory: Any, hold: np.ndarray) -> list[float]:
    """The largest holding input |N q_d| per input over the run: the fallback's command rides on it."""
    reach = [0.0] * rig.m
    for pos in _reference(config, trajectory):
        for j, v in enumerate(hold @ np.asarray(pos)):
            reach[j] = max(reach[j], abs(float(v)))
    return reach


def build_supervisor(
    config: LabConfig, rig: RigModel, candidate: Controller, trajectory: Any, period_s: float, slots: Any
) -> SimplexSupervisor:
    """The candidate under the simplex supervisor: the LQR fallback and its certificate (ConfigError
    in one line, naming why, when the rig has none)."""
    sup = config.supervisor
    if sup.fallback == "dla":
        raise ConfigError(
            f"supervisor.fallback: 'dla': no certificate for the DLA fallback on rig {rig.name}: the law "
            "carries states of its own (the unspecified axes' desired history, K_D) that a level set of "
            "the tracking error alone does not bound; use fallback = 'lqr'"
        )
    a, b = rig.linearized()
    lq = config.controller.lqr
    n = rig.n
    hold = holding_gain(np.asarray(a, dtype=float), np.asarray(b, dtype=float), n, rig.specified_indices)
    held = holding_reach(rig, config, trajectory, hold) if hold is not None else ()
    states = [*(f"{x.name} position" for x in rig.axes), *(f"{x.name} rate" for x in rig.axes)]
    try:
        cert = lqr_certificate(
            np.asarray(a, dtype=float),
            np.asarray(b, dtype=float),
            lq.q_diag,
            lq.r,
            period_s,
            certificate_limits(rig, config, trajectory),
            config.safety.max_volts,
            sup.margin,
            hold,
            held,
            states,
        )
    except ConfigError as err:
        raise ConfigError(
            f"{err} on rig {rig.name}; a plugin on it needs supervisor.enabled = false"
        ) from err
    fallback = build_law(rig, "lqr", config.controller, period_s, trajectory)
    return SimplexSupervisor(
        candidate,
        fallback,
        cert,
        specified=rig.specified_indices,
        input_limit=config.safety.max_volts,
        rho=sup.rho,
        handback=sup.handback,
        handback_ratio=sup.handback_ratio,
        dwell_ticks=math.ceil(sup.dwell_s / period_s),
        slots=slots,
    )


def sim_fields_for(config: LabConfig, rig: RigModel) -> tuple[str, ...]:
    """The simulator's own tick fields of a run: the rig's auxiliary states and, with a schedule, the
    disturbance on each pushed axis (none on a real rig, so its logs keep their layout)."""
    if config.backend != "sim":
        return ()
    names = [a.name for a in rig.axes]
    for i, d in enumerate(config.sim.disturbances):
        if d.axis not in names:
            raise ConfigError(
                f"sim.disturbances[{i}].axis: {d.axis!r} is not an axis of rig {rig.name} "
                f"(its axes: {', '.join(names)})"
            )
    return sim_fields(rig, [d.axis for d in config.sim.disturbances])


def schema_for(config: LabConfig) -> TickSchema:
    """The tick layout of runs of the configured rig (with what its observer and law add)."""
    return run_schema(rig_model(config), config)


def run_schema(rig: RigModel, config: LabConfig) -> TickSchema:
    """The tick layout of ``rig`` under ``config``: the rig's fields, then the observer's (d̂ per input)
    and the law's (z_I), and a simulated run's own fields after the timing block."""
    return tick_schema(rig, extra_fields(rig, config), sim=sim_fields_for(config, rig))


def build_observer(config: LabConfig, rig: RigModel, period_s: float) -> Observer:
    """The configured observer (``[observer]``, :func:`build_observer_for`)."""
    return build_observer_for(rig, config.observer, sensors_section(config), period_s)


def observer_start_rates(config: LabConfig, rig: RigModel, trajectory: Any) -> list[float]:
    """q̇ the observer starts from: ``observer.initial_rates``, else what the rig says of the start
    (``RigModel.start_rates``: the trajectory's rates at t = 0)."""
    rates = config.observer.initial_rates
    if rates is None:
        return rig.start_rates(trajectory)
    if len(rates) != rig.n:
        units = ", ".join(f"{a.name} {a.kind.unit_text[1]}" for a in rig.axes)
        raise ConfigError(
            f"observer.initial_rates: {list(rates)} has {len(rates)} values; rig {rig.name} needs {rig.n}, "
            f"one per axis ({units})"
        )
    return [float(v) for v in rates]


def observer_start_refusal(config: LabConfig, pipeline: ControlPipeline) -> str | None:
    """One line when a simulated run starts at rates the observer does not start from, or None.

    The law acts on the first tick, so an estimate that starts off the plant's rates by more than the
    sensors resolve in one tick (a count per period) is wrong exactly when the law first needs it: the
    rolling wheel starts rolling, the Chapter 3 cart's pendulum at 15 rad/s. A config that sets
    ``observer.initial_rates`` says where the observer starts (a study of its start error may differ).
    """
    if config.backend != "sim" or config.sim.exact_states or config.observer.initial_rates is not None:
        return None
    rig = rig_model(config)
    initial = config.sim.initial
    keys = list(type(initial).model_fields)[rig.n : 2 * rig.n]  # positions, then rates (rigs.base)
    count = {i: 0.0 for i in range(rig.n)}
    for i, scale in zip(rig.measured_axes, rig.sensor_scales(sensors_section(config)), strict=True):
        count[i] = max(count[i], 1.0 / abs(scale.counts_per_unit))
    for i, (axis, key) in enumerate(zip(rig.axes, keys, strict=True)):
        true, start = float(getattr(initial, key)), pipeline.start_rates[i]
        if abs(true - start) > count[i] * config.loop.rate_hz:
            unit = axis.kind.unit_text[1]
            want = [float(getattr(initial, k)) for k in keys]
            return (
                f"observer: starts at {axis.estimate_fields[1]} = {start:g} {unit}, the run at "
                f"sim.initial.{key} = {true:g} {unit}, and the law acts on the first tick, before the "
                f"estimate can converge: set observer.initial_rates = {want} "
                f"({', '.join(f'{a.name} {a.kind.unit_text[1]}' for a in rig.axes)})"
            )
    return None


def certificate_start_refusal(config: LabConfig, pipeline: ControlPipeline) -> str | None:
    """One line when a supervised simulated run starts outside the certificate, or None.

    The fallback is verified only from inside {eᵀPe ≤ c}: a run that starts outside (the Chapter 3
    cart's pendulum at 15 rad/s) would hand a plugin's first mistake to a fallback that cannot catch it.
    """
    sup = pipeline.supervisor
    if sup is None or config.backend != "sim":
        return None
    rig = rig_model(config)
    initial = config.sim.initial
    keys = list(type(initial).model_fields)[: 2 * rig.n]  # positions, then rates (rigs.base)
    e = np.array([float(getattr(initial, k)) for k in keys])
    pos, vel, _ = pipeline.trajectory.sample(0.0)
    for j, i in enumerate(rig.specified_indices):
        e[i] -= pos[j]
        e[rig.n + i] -= vel[j]
    cert = sup.certificate
    ratio = float(e @ cert.p @ e) / cert.c
    if ratio <= 1.0:
        return None
    worst = int(np.argmax([abs(v) * math.sqrt(cert.p[i, i]) for i, v in enumerate(e)]))  # most of V
    unit = rig.axes[worst % rig.n].kind.unit_text[worst // rig.n]
    return (
        f"supervisor: the run starts outside the certificate (eᵀPe/c = {ratio:.3g} at t = 0, "
        f"sim.initial.{keys[worst]} = {e[worst]:g} {unit} off the reference): the LQR fallback is verified "
        "only from inside it; start inside, or set supervisor.enabled = false"
    )


def build_pipeline(
    config: LabConfig,
    *,
    controller: str | None = None,
    antistiction: bool | None = None,
    base_dir: Path | None = None,
    candidate: Controller | None = None,
) -> ControlPipeline:
    """Build and validate everything before anything runs (ConfigError / TrajectoryError).

    ``candidate`` stands in for a plugin law under the supervisor (a replay's logged answers)."""
    rig = rig_model(config)
    sim_fields_for(config, rig)  # a disturbance on an axis the rig does not have is refused here
    period_s = 1.0 / config.loop.rate_hz
    kind = controller if controller is not None else config.controller.kind
    trajectory = rig.trajectory(
        config.trajectory, config.rig.limits, config.safety.max_volts, base_dir, config.loop.duration_s
    )
    extra = observer_fields(rig, config.observer.kind)
    own = len(rig.extra_fields)  # the rig's own extra fields come first (rigs.schema)
    fields = extra_fields(rig, config, kind)
    layout = ControlLayout(rig.n, rig.m, own + len(fields))
    if registry.is_builtin(kind):
        law = build_law(rig, kind, config.controller, period_s, trajectory)
    elif candidate is not None:
        law = candidate
    else:
        registry.check_kind(kind)
        law = build_plugin(config, rig, kind, period_s)
    dla = config.controller.dla
    if kind == "dla" and dla.integral_gain_per_s > 0:
        law = IntegralAction.from_dla(
            law,
            dla,
            layout=layout,
            specified=rig.specified_indices,
            saturation=config.safety.max_volts,
            slots=layout.extra[own + len(extra) : own + len(extra) + len(control_extras(rig, config))],
        )
    if supervised(config, kind):
        n_sup = len(supervisor_fields([u.name for u in rig.inputs]))
        law = build_supervisor(
            config, rig, law, trajectory, period_s, layout.extra[own + len(fields) - n_sup :]
        )
    observer = build_observer(config, rig, period_s)
    start = observer_start_rates(config, rig, trajectory)
    use_ff = config.antistiction.enabled if antistiction is None else antistiction
    ff = FrictionFeedForward(config.antistiction, rig.input_gain) if use_ff else None
    return ControlPipeline(
        layout=layout,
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
        compensate_disturbance=bool(extra) and config.observer.kalman.compensate,
        disturbance_slots=layout.extra[own : own + len(extra)],
        disturbance_limit=config.observer.kalman.max_compensation,
        start_rates=start,
    )


def live_fields_for(config: LabConfig) -> tuple[str, ...]:
    """The live-stream fields of the configured rig (see ``labd.loop.live_fields``)."""
    from labd.loop import live_fields

    rig = rig_model(config)
    extra = extra_fields(rig, config)
    layout = ControlLayout(rig.n, rig.m, len(rig.extra_fields) + len(extra))
    return live_fields(tick_schema(rig, extra), layout)
