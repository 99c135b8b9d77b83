"""The run kinds ``POST /runs`` accepts: one pydantic request model + one function that makes a RunSpec.

Adding a kind (the system-identification step test, say) is two things in its own module::

    class StepRunRequest(RunRequestBase):
        kind: Literal["sysid_step"]
        ...

    def step_to_spec(request: StepRunRequest, ctx: RunContext) -> RunSpec: ...

    register_run_kind(StepRunRequest, step_to_spec)

and the module's name appended to :data:`RUN_KIND_MODULES`. ``register_run_kind(..., after_run=fn)``
adds work on the finished log (``fn(config, kind, log_path) -> dict``, e.g. a fit), shown as the run's
``analysis``. ``POST /runs`` is a union discriminated
on ``kind`` over every registered model; ``to_spec`` raises :class:`~labd.errors.ConfigError`
(or a subclass) naming the field and the limit, which the API answers with 422 before anything moves.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar, get_args

from pydantic import BaseModel, ConfigDict

from labd.config import LabConfig, validate_config
from labd.errors import ConfigError

if TYPE_CHECKING:
    from labd.runs import RunSpec

#: modules that register run kinds when imported (``labd.api.create_app`` imports them)
RUN_KIND_MODULES: list[str] = [
    "labd.api.trajectory_kind",
    "sysid.api_kind",  # sysid_step, friction_ramp (fit afterwards: sysid.api_kind.fit_after_run)
]

#: config sections a request's ``overrides`` may change; the rig, the safety limits, the log
#: directory, the backend and the API itself are the daemon's own config and stay as configured
OVERRIDABLE_SECTIONS: frozenset[str] = frozenset({"controller", "observer", "antistiction", "trajectory"})

#: keys of those sections a request may not set: a request never names a file on the daemon's host
#: (a trajectory table comes as data, ``trajectory.points``, or by name from ``api.trajectory_dir``)
CLIENT_FORBIDDEN_KEYS: dict[str, str] = {
    "trajectory.csv_path": "a run request cannot name a file: send trajectory.points, or trajectory.table "
    "(the name of a table in the daemon's api.trajectory_dir)",
}


class RunRequestBase(BaseModel):
    """Base of every run request body: unknown fields are errors (422 naming the field)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


@dataclass(frozen=True)
class RunContext:
    """What a ``to_spec`` function may know about the daemon."""

    config: LabConfig  # the daemon's resolved config
    backend: str  # backend name
    max_rate_hz: float  # the fastest tick rate the backend can pace
    supports_on_blocks: bool
    log_dir: Path  # where run logs go

    def config_with(self, overrides: Mapping[str, Any], *, field: str = "overrides") -> LabConfig:
        """The daemon's config with a request's ``{"section.key": value}`` overrides applied and validated.

        Only :data:`OVERRIDABLE_SECTIONS` may be changed; errors name ``field.section.key``.
        """
        raw = self.config.model_dump(by_alias=True, mode="json")
        for key, value in overrides.items():
            section = key.split(".", 1)[0]
            if section not in OVERRIDABLE_SECTIONS:
                raise ConfigError(
                    f"{field}.{key}: section {section!r} cannot be changed by a run request "
                    f"(allowed: {', '.join(sorted(OVERRIDABLE_SECTIONS))})"
                )
            if key in CLIENT_FORBIDDEN_KEYS:
                raise ConfigError(f"{field}.{key}: {CLIENT_FORBIDDEN_KEYS[key]}")
            try:
                _set_dotted(raw, key, value)
            except ConfigError as err:
                raise ConfigError(f"{field}.{key}: {err}") from err
        return validate_config(raw, where=field)

    def check_rate(self, rate_hz: float, *, field: str = "rate_hz") -> None:
        """422 material when the backend cannot pace ``rate_hz``."""
        if rate_hz > self.max_rate_hz * (1 + 1e-9):
            raise ConfigError(
                f"{field}: {rate_hz:g} Hz is above what the {self.backend!r} backend can pace "
                f"(<= {self.max_rate_hz:g} Hz)"
            )


M = TypeVar("M", bound=RunRequestBase)


#: ``after_run(config, kind, log_path) -> dict``: work on a finished run's log (a sysid fit); its answer
#: is shown as the run's ``analysis``
AfterRun = Callable[[LabConfig, str, Path], dict[str, Any]]


@dataclass(frozen=True)
class RunKind(Generic[M]):
    name: str
    request_model: type[M]
    to_spec: Callable[[M, RunContext], RunSpec]
    after_run: AfterRun | None = None


_KINDS: dict[str, RunKind[Any]] = {}


def register_run_kind(
    model: type[M], to_spec: Callable[[M, RunContext], RunSpec], *, after_run: AfterRun | None = None
) -> None:
    """Make ``POST /runs`` accept ``model`` (its ``kind: Literal["name"]`` field picks it).

    ``after_run``, if given, is called (in a worker thread of the daemon) once a run of this kind has
    ended ``done`` with its log closed; what it returns becomes the run's ``analysis``.
    """
    field = model.model_fields.get("kind")
    names = get_args(field.annotation) if field is not None else ()
    if len(names) != 1 or not isinstance(names[0], str):
        raise TypeError(f"{model.__name__}: needs a field kind: Literal['<name>'] with one value")
    name = names[0]
    existing = _KINDS.get(name)
    if existing is not None and existing.request_model is not model:
        raise ValueError(f"run kind {name!r} is already registered by {existing.request_model.__name__}")
    _KINDS[name] = RunKind(name, model, to_spec, after_run)


def load_run_kinds() -> dict[str, RunKind[Any]]:
    """Import :data:`RUN_KIND_MODULES` and return the registered kinds by name."""
    for module in RUN_KIND_MODULES:
        importlib.import_module(module)
    return dict(_KINDS)


def _set_dotted(raw: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    if any(not p for p in parts) or len(parts) < 2:
        raise ConfigError("not of the form section.key")
    node = raw
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{part} is a value, not a section")
        node = child
    node[parts[-1]] = value
