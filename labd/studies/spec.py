"""Study specs in TOML: ``labd sweep`` (a space of overrides) and ``labd tune`` (a search space over the
controller constants, scenarios to score them on, held-out scenarios to report on).

A spec is refused before any trial starts, with one line: an unknown key, a key the config does not
have, an empty space, a value the config refuses (every trial's config is built up front).
"""

from __future__ import annotations

import errno
import hashlib
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from controllers import registry
from labd.config import CONFIG_MAX_BYTES, LabConfig, config_dir, format_errors, load_config
from labd.core.errors import ConfigError, UnsafeFileError
from labd.core.safefiles import read_file
from labd.studies.space import Distribution, RandomBlock, Space, Strict, check_key, flatten, is_distribution

#: summary figures that are not numbers: never a metric
_NOT_METRICS = {"run_id", "log", "status", "faults"}
DEFAULT_METRICS = ["rms_tracking_error_m", "max_abs_tracking_error_m", "max_abs_pendulum_rad"]


class StudyBlock(Strict):
    """``[study]``: what every trial shares."""

    name: str = Field(min_length=1)
    config: str = "lab-cart.toml"  # a shipped config's file name, or a path (relative to the spec)
    duration_s: float | None = Field(None, gt=0)  # simulated seconds per trial (default: loop.duration_s)
    rate_hz: float | None = Field(None, gt=0)
    controller: str | None = None  # a built-in or installed plugin, by name (controllers.registry)
    metrics: list[str] = Field(default_factory=lambda: list(DEFAULT_METRICS), min_length=1)
    logs: str | None = None  # directory for the trials' MCAP logs (default: <out>/logs); shared storage
    workers: int = Field(2, ge=1)  # workers of the local cluster (--workers overrides)

    @model_validator(mode="after")
    def _controller(self) -> StudyBlock:
        if self.controller is not None:
            try:
                registry.check_installed(self.controller, "study.controller")
            except ConfigError as err:
                raise ValueError(str(err)) from err
        return self

    @model_validator(mode="after")
    def _metrics(self) -> StudyBlock:
        figures = _summary_keys()
        for m in self.metrics:
            if m not in figures or m in _NOT_METRICS:
                known = ", ".join(k for k in figures if k not in _NOT_METRICS)
                raise ValueError(f"metric {m!r} is not a run summary figure (known: {known})")
        return self


class SweepSpec(Space):
    """A sweep: ``[study]`` plus ``[fixed]``, ``[grid]``, ``[zip]``, ``[random]`` at the top level."""

    study: StudyBlock

    @model_validator(mode="after")
    def _varies(self) -> SweepSpec:
        if not self.varied:
            raise ValueError("empty search space: give [grid], [zip] or [random.draw] keys to vary")
        return self


def _base_only() -> dict[str, dict[str, Any]]:
    return {"base": {}}


class TuneBlock(Strict):
    """``[tune]``: the search over ``space`` with Optuna's TPE sampler (seeded)."""

    trials: int = Field(ge=1)  # candidate constant sets
    seed: int = 0
    objective: str = "rms_tracking_error_m"
    aggregate: Literal["mean", "max"] = "mean"  # over the scenarios
    batch: int | None = Field(None, ge=1)  # candidates in flight at once (default: the workers)
    space: dict[str, Distribution]
    baselines: dict[str, dict[str, Any]] = Field(default_factory=_base_only)  # name -> overrides

    @model_validator(mode="after")
    def _space(self) -> TuneBlock:
        if not self.space:
            raise ValueError("space: empty search space: give the constants to search")
        return self


class TuneSpec(Strict):
    """A tuning study: ``[study]``, ``[tune]`` (+ ``[tune.space]``), ``[scenarios]``, ``[holdout]``."""

    study: StudyBlock
    tune: TuneBlock
    scenarios: Space = Space()
    holdout: Space | None = None


def _normalise(raw: dict[str, Any]) -> dict[str, Any]:
    """Dotted keys written as TOML tables become flat quoted keys."""
    out = dict(raw)
    for block in ("fixed", "grid", "zip"):
        if isinstance(out.get(block), dict):
            out[block] = flatten(out[block])
    if isinstance(out.get("random"), dict) and isinstance(out["random"].get("draw"), dict):
        out["random"] = {**out["random"], "draw": flatten(out["random"]["draw"], leaf=is_distribution)}
    return out


def _normalise_tune(raw: dict[str, Any]) -> dict[str, Any]:
    out = dict(raw)
    tune = out.get("tune")
    if isinstance(tune, dict):
        tune = dict(tune)
        if isinstance(tune.get("space"), dict):
            tune["space"] = flatten(tune["space"], leaf=is_distribution)
        if isinstance(tune.get("baselines"), dict):
            tune["baselines"] = {
                k: flatten(v) if isinstance(v, dict) else v for k, v in tune["baselines"].items()
            }
        out["tune"] = tune
    for block in ("scenarios", "holdout"):
        if isinstance(out.get(block), dict):
            out[block] = _normalise(out[block])
    return out


def read_spec_text(path: Path) -> tuple[str, dict[str, Any]]:
    try:
        text = read_file(path, max_bytes=CONFIG_MAX_BYTES).decode("utf-8")  # regular, no link, no wait
    except UnsafeFileError as err:
        if err.errno == errno.ENOENT:
            raise ConfigError(f"study spec {path} does not exist") from None
        raise ConfigError(f"study spec {path}: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"study spec {path}: cannot read it: {err}") from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None


def load_sweep(path: str | Path) -> tuple[SweepSpec, str]:
    """The validated sweep spec and its text; keys are checked against the config schema."""
    p = Path(path)
    text, raw = read_spec_text(p)
    spec = _validate(SweepSpec, _normalise(raw), p)
    for key in spec.all_keys():
        check_key(key, str(p))
    return spec, text


def load_tune(path: str | Path) -> tuple[TuneSpec, str]:
    p = Path(path)
    text, raw = read_spec_text(p)
    spec = _validate(TuneSpec, _normalise_tune(raw), p)
    keys = list(spec.tune.space) + spec.scenarios.all_keys()
    keys += spec.holdout.all_keys() if spec.holdout is not None else []
    for overrides in spec.tune.baselines.values():
        keys += list(overrides)
    for key in keys:
        check_key(key, str(p))
    if spec.tune.objective in _NOT_METRICS or spec.tune.objective not in _summary_keys():
        raise ConfigError(f"{p}: tune.objective: {spec.tune.objective!r} is not a run summary figure")
    return spec, text


def _summary_keys() -> tuple[str, ...]:
    from labd.runs import summary_figures

    return summary_figures()


def _validate(model: Any, raw: dict[str, Any], path: Path) -> Any:
    try:
        return model.model_validate(raw)
    except ValidationError as err:
        raise ConfigError(f"{path}: " + "; ".join(format_errors(err, model))) from None


def base_config_path(study: StudyBlock, spec_path: Path) -> Path:
    """``study.config``: a path (absolute, or relative to the spec) or a shipped config's name."""
    given = Path(study.config)
    if given.is_absolute():
        return given
    beside = spec_path.parent / given
    if beside.is_file():
        return beside.resolve()
    return config_dir() / given


def base_config(study: StudyBlock, spec_path: Path, overrides: list[str] = ()) -> LabConfig:  # type: ignore[assignment]
    return load_config(base_config_path(study, spec_path), list(overrides))


def spec_digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


__all__ = [
    "DEFAULT_METRICS",
    "Distribution",
    "RandomBlock",
    "Space",
    "StudyBlock",
    "SweepSpec",
    "TuneBlock",
    "TuneSpec",
    "base_config",
    "base_config_path",
    "load_sweep",
    "load_tune",
    "spec_digest",
]
