"""Runs as plain data: what to run (:class:`RunSpec`), how it went (:class:`RunResult`).

A run is described completely before anything moves, validated by :func:`resolve_run`, and executed by
the loop (:mod:`labd.loop`) inside the loop's own process (:mod:`labd.loopproc`). Kinds are open: a
closed-loop trajectory, or an open-loop voltage profile for system identification; each is registered
once in :mod:`labd.runkinds`.
"""

from __future__ import annotations

import enum
import math
import secrets
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from controllers.profile import VoltageProfile
from labd.config import LabConfig, load_config
from labd.core.errors import ConfigError
from labd.runfigures import run_tracker, summary_maxima
from labd.runkinds.registry import RunKind, run_kind
from logs.record import TickSchema
from rigs.base import RigModel
from rigs.schema import sim_fields, tick_schema

__all__ = [
    "SUMMARY_KEYS",
    "ResolvedRun",
    "RunKind",
    "RunResult",
    "RunSpec",
    "RunState",
    "VoltageProfile",
    "new_run_id",
    "resolve_run",
    "run_kind",
]


class RunState(enum.Enum):
    """Lifecycle of one run (and of the rig's current run slot)."""

    IDLE = "idle"
    STARTING = "starting"
    RUNNING = "running"
    STOPPING = "stopping"
    DONE = "done"
    FAILED = "failed"
    ABORTED = "aborted"

    @property
    def finished(self) -> bool:
        return self in (RunState.DONE, RunState.FAILED, RunState.ABORTED)


@dataclass
class RunSpec:
    """One run, as data. ``None`` fields take the config's value."""

    kind: str = "trajectory"
    duration_s: float | None = None  # default: loop.duration_s, or the profile's duration
    rate_hz: float | None = None  # default: loop.rate_hz
    controller: str | None = None  # a kind of controllers.registry (default: controller.kind)
    antistiction: bool | None = None  # default: antistiction.enabled
    overrides: list[str] = field(default_factory=list)  # section.key=value, as --set
    realtime: bool | None = None  # None: the backend's own clock; True: host-paced; False: fast
    out: Path | None = None  # log path (default: <log.dir>/<run_id>.mcap)
    on_blocks: bool = False  # pendulum locked, cart lifted (system identification)
    profile: VoltageProfile | None = None  # open-loop command (sysid kinds)
    label: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)
    started_by: str = ""  # the signed-in user who asked for the run (the daemon's runs)


@dataclass(frozen=True)
class RunResult:
    """How a run ended: its state, where its log is, and the summary (see :data:`SUMMARY_KEYS`)."""

    run_id: str
    state: RunState
    log_path: Path | None
    summary: dict[str, Any]


#: keys every run summary has; values are None where they do not apply. The rig adds its own maxima
#: (the cart's ``max_abs_pendulum_rad`` and ``max_abs_volts``; other rigs' are named after their fields)
SUMMARY_KEYS: tuple[str, ...] = (
    "run_id",
    "log",
    "status",
    "ticks",
    "ticks_logged",
    "rate_hz",
    "duration_s",
    "rms_tracking_error_m",
    "max_abs_tracking_error_m",
    "late_ticks",
    "lateness_p50_us",
    "lateness_p99_us",
    "lateness_max_us",
    "work_p99_us",
    "faults",
)


def summary_figures() -> tuple[str, ...]:
    """Every figure a run summary can carry: :data:`SUMMARY_KEYS` plus each rig's own maxima (the cart's
    ``max_abs_pendulum_rad``, ``max_abs_volts`` …), the angular tracking errors and the DAQ's gaps."""
    from rigs.registry import available_rigs, rig_class

    out = [*SUMMARY_KEYS, "rms_tracking_error_rad", "max_abs_tracking_error_rad", "daq_gap_ticks"]
    for name in available_rigs():
        cls = rig_class(name)
        rig = cls(cls.plant_model())
        tracker = run_tracker(rig, tick_schema(rig, sim=sim_fields(rig)))  # the rig's own figures
        extra = tracker.summary() if tracker is not None else {}
        for key in [*summary_maxima(rig, [0.0] * rig.n, [0.0] * rig.m), *extra]:
            if key not in out and not isinstance(extra.get(key), str):
                out.append(key)
    return tuple(out)


@dataclass(frozen=True)
class ResolvedRun:
    """A validated run: the spec, the run's own config (overrides applied) and what follows from them."""

    run_id: str
    spec: RunSpec
    kind: RunKind[Any]
    config: LabConfig
    rate_hz: float
    duration_s: float
    n_ticks: int
    log_path: Path

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @cached_property
    def rig(self) -> RigModel:
        """The rig model the run's controllers believe (from the run's own config)."""
        from labd.assembly import rig_model

        return rig_model(self.config)

    @cached_property
    def schema(self) -> TickSchema:
        """The run's tick layout: the rig's, what its observer and law add, and a simulated run's own
        fields."""
        from labd.assembly import run_schema

        return run_schema(self.rig, self.config)

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


def new_run_id(kind: str) -> str:
    """A sortable, unique run id: ``20261214-174715-trajectory-3fa2``."""
    return f"{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}-{kind}-{secrets.token_hex(2)}"


def resolve_run(config: LabConfig, spec: RunSpec, *, run_id: str | None = None) -> ResolvedRun:
    """Validate a spec against a config (before anything moves) and derive the run's own config.

    Raises :class:`ConfigError` naming the bad field and its limit.
    """
    kind = run_kind(spec.kind)
    overrides = list(spec.overrides)
    if spec.controller is not None:
        if kind.open_loop:
            raise ConfigError(f"run kind {kind.name!r} is open-loop: it takes no controller")
        overrides.append(f"controller.kind={spec.controller}")
    if spec.antistiction is not None:
        overrides.append(f"antistiction.enabled={'true' if spec.antistiction else 'false'}")
    if spec.rate_hz is not None:
        overrides.append(f"loop.rate_hz={_toml_float(spec.rate_hz, 'rate_hz', 'Hz')}")
    if kind.open_loop:
        if spec.profile is None:
            raise ConfigError(f"run kind {kind.name!r} needs a voltage profile")
    elif spec.profile is not None:
        raise ConfigError(f"run kind {kind.name!r} is closed-loop: it takes no voltage profile")
    if spec.duration_s is not None:
        duration = _finite(spec.duration_s, "duration_s", "s")
        if duration <= 0:
            raise ConfigError(f"duration_s: {spec.duration_s!r} is not > 0 (s)")
    elif spec.profile is not None:
        duration = spec.profile.duration_s
    else:
        duration = config.loop.duration_s
    overrides.append(f"loop.duration_s={_toml_float(duration, 'duration_s', 's')}")
    run_config = load_config(base=config.to_toml_dict(), overrides=overrides)
    rate = run_config.loop.rate_hz
    if spec.profile is not None and spec.profile.max_abs_volts > run_config.safety.max_volts:
        raise ConfigError(
            f"profile: {spec.profile.max_abs_volts:g} V is beyond safety.max_volts "
            f"{run_config.safety.max_volts:g} V"
        )
    n_ticks = round(duration * rate)
    if n_ticks < 1:
        raise ConfigError(f"duration_s: {duration!r} s is shorter than one tick at {rate:g} Hz")
    rid = run_id or new_run_id(kind.name)
    log_path = Path(spec.out) if spec.out is not None else Path(run_config.log.dir) / f"{rid}.mcap"
    return ResolvedRun(rid, spec, kind, run_config, rate, duration, n_ticks, log_path)


def _finite(value: float, name: str, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: {value!r} is not a number ({unit})") from None
    if not math.isfinite(v):
        raise ConfigError(f"{name}: {value!r} is not finite ({unit})")
    return v


def _toml_float(value: float, name: str, unit: str) -> str:
    return repr(_finite(value, name, unit))
