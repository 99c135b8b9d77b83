"""The one registry of run kinds: what the loop needs of a kind, and how ``POST /runs`` accepts it.

A kind is registered once, with everything about it::

    class StepRunRequest(RunRequestBase):
        kind: Literal["sysid_step"]
        ...

    def step_to_spec(request: StepRunRequest, ctx: RunContext) -> RunSpec: ...

    register_run_kind(StepRunRequest, step_to_spec, open_loop=True, balancing=False)

in its own module, whose name is appended to :data:`RUN_KIND_MODULES`. ``open_loop``: the command comes
from :attr:`RunSpec.profile`, not from the control law; ``balancing``: the pendulum is held upright, so
the pendulum angle limit applies. ``after_run=fn`` adds work on the finished log
(``fn(config, kind, log_path) -> dict``, e.g. a fit), shown as the run's ``analysis``. ``POST /runs`` is
a union discriminated on ``kind`` over every registered request model; ``to_spec`` raises
:class:`~labd.core.errors.ConfigError` (or a subclass) naming the field and the limit, which the API answers
with 422 before anything moves.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar, get_args

from pydantic import BaseModel, ConfigDict

from labd.config import LabConfig, validate_config
from labd.core.errors import ConfigError

if TYPE_CHECKING:
    from labd.runs import RunSpec

#: modules that register run kinds when imported (:func:`load_run_kinds` imports them)
RUN_KIND_MODULES: list[str] = [
    "labd.runkinds.trajectory",  # trajectory
    "labd.runkinds.sysid",  # sysid_step, friction_ramp (fit afterwards: labd.runkinds.sysid.fit_after_run)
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
    """A kind of run: what the loop does with it, and the request body that asks for it."""

    name: str
    open_loop: bool  # the command comes from RunSpec.profile, not from the control law
    balancing: bool  # the pendulum is held upright: the pendulum angle limit applies
    request_model: type[M]
    to_spec: Callable[[M, RunContext], RunSpec]
    after_run: AfterRun | None = None
    description: str = ""

    def __reduce__(self) -> tuple[Any, ...]:
        # a resolved run crosses to the loop process with what the loop needs of its kind, not the
        # request model and functions (which may live in a module that process never imports)
        return (_revive, (self.name, self.open_loop, self.balancing, self.description))


_KINDS: dict[str, RunKind[Any]] = {}
_loaded = False


def register_run_kind(
    model: type[M],
    to_spec: Callable[[M, RunContext], RunSpec],
    *,
    open_loop: bool,
    balancing: bool,
    after_run: AfterRun | None = None,
    description: str = "",
) -> RunKind[M]:
    """Register a kind; ``model``'s ``kind: Literal["name"]`` field names it. Returns the kind.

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
    text = description or (model.__doc__ or "")
    kind = RunKind(name, open_loop, balancing, model, to_spec, after_run, text)
    _KINDS[name] = kind
    return kind


def load_run_kinds() -> dict[str, RunKind[Any]]:
    """Import :data:`RUN_KIND_MODULES` (once) and return every registered kind by name."""
    global _loaded
    if not _loaded:
        for module in RUN_KIND_MODULES:
            importlib.import_module(module)
        _loaded = True
    return dict(_KINDS)


def run_kind(name: str) -> RunKind[Any]:
    """The kind called ``name``; a ConfigError naming the known ones otherwise."""
    kinds = load_run_kinds()
    try:
        return kinds[name]
    except KeyError:
        raise ConfigError(f"unknown run kind {name!r}; known: {', '.join(sorted(kinds))}") from None


def _revive(name: str, open_loop: bool, balancing: bool, description: str) -> RunKind[Any]:
    """The registered kind of that name, or (registered only where the run was resolved) its loop facts."""
    known = load_run_kinds().get(name)
    if known is not None and (known.open_loop, known.balancing) == (open_loop, balancing):
        return known
    return RunKind(name, open_loop, balancing, RunRequestBase, _not_here, None, description)


def _not_here(request: RunRequestBase, ctx: RunContext) -> RunSpec:
    raise ConfigError("this run kind was registered in another process: submit its requests there")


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
