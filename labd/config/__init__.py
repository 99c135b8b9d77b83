"""labd's one configuration format: TOML, validated by pydantic, with named, unit-bearing errors.

Each package owns its sections (``controllers.config``, ``rigs.cart.config``, ``hw.sim_config``,
``hw.can.config``, ``sysid.config``; the loop, safety, log and API blocks live here): this module
composes them into :class:`LabConfig` and re-exports them, so ``from labd.config import X`` works for all.

Every command takes ``--config FILE`` and repeated ``--set section.key=value`` overrides. An unknown
key is an error; a bad value names the key, the value and the unit or range it should be in.
"""

from __future__ import annotations

import copy
import errno
import re
import tomllib
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError, model_validator

from controllers.config import (
    MAX_TABLE_ROWS,
    AntistictionConfig,
    ControllerConfig,
    DlaParams,
    LinearParams,
    LqrParams,
    ObserverConfig,
    SupervisorConfig,
    TrajectoryConfig,
)
from controllers.tuning_config import TuneLinearConfig
from hw.base import BackendSetup
from hw.can.config import CanConfig, CanFrameIdsConfig
from hw.sim_config import (
    AmplifierParams,
    DaqParams,
    Disturbance,
    FrictionParams,
    SimConfig,
)
from labd.config.elements import is_element_item, whole_items
from labd.config.paramsets import apply_parameter_sets
from labd.config.run import LogConfig, LoopConfig, SafetyConfig
from labd.config.service import ApiConfig, StateConfig
from labd.core.errors import ConfigError, UnsafeFileError
from labd.core.safefiles import read_file
from labd.core.section import LARGE, MAX_RUN_S, Section, q
from rigs.cart.config import (
    EncoderParams,
    IdealCartPlant,
    InitialState,
    LimitParams,
    PlantParams,
    SimEncoderParams,
)
from rigs.config import RigConfig
from sysid.config import FrictionTestConfig, ParamsConfig, StepTestConfig, SysidConfig

__all__ = [
    "LARGE",
    "MAX_RUN_S",
    "MAX_TABLE_ROWS",
    "AmplifierParams",
    "AntistictionConfig",
    "ApiConfig",
    "CanConfig",
    "CanFrameIdsConfig",
    "ControllerConfig",
    "DaqParams",
    "Disturbance",
    "DlaParams",
    "EncoderParams",
    "FrictionParams",
    "FrictionTestConfig",
    "IdealCartPlant",
    "InitialState",
    "LabConfig",
    "LimitParams",
    "LinearParams",
    "LogConfig",
    "LoopConfig",
    "LqrParams",
    "ObserverConfig",
    "ParamsConfig",
    "PlantParams",
    "RigConfig",
    "SafetyConfig",
    "Section",
    "SimConfig",
    "SimEncoderParams",
    "StateConfig",
    "StepTestConfig",
    "SupervisorConfig",
    "SysidConfig",
    "TrajectoryConfig",
    "apply_parameter_sets",
    "backend_setup",
    "config_dir",
    "default_config_path",
    "load_config",
    "plugin_params",
    "q",
    "upgrade_logged",
    "validate_logged_config",
]


class LabConfig(Section):
    """The whole resolved configuration of one labd process."""

    name: str = q("lab-cart", "text: a label for this configuration")
    backend: str = q("sim", "hardware backend name (see `labd backends`)")
    rig: RigConfig = RigConfig()
    sim: SimConfig = SimConfig()
    can: CanConfig = CanConfig()
    controller: ControllerConfig = ControllerConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    observer: ObserverConfig = ObserverConfig()
    antistiction: AntistictionConfig = AntistictionConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    loop: LoopConfig = LoopConfig()
    safety: SafetyConfig = SafetyConfig()
    log: LogConfig = LogConfig()
    sysid: SysidConfig = SysidConfig()
    params: ParamsConfig = ParamsConfig()
    api: ApiConfig = ApiConfig()
    state: StateConfig = StateConfig()
    tune_linear: TuneLinearConfig = TuneLinearConfig()

    @model_validator(mode="after")
    def _rig_sections(self) -> LabConfig:
        """Validate the blocks the rig model owns with the rig's own models (defaults where absent)."""
        from rigs.registry import rig_class

        try:
            cls = rig_class(self.rig.model)
        except ConfigError as err:
            raise SectionErrors([str(err)]) from err
        problems: list[str] = []
        owned = cls.config_sections()
        for path, model in owned.items():
            section, key = path.split(".")
            holder = getattr(self, section)
            value = getattr(holder, key)
            if isinstance(value, model):
                continue
            try:
                holder.__dict__[key] = model.model_validate(value if value is not None else {})
            except ValidationError as err:
                # a block's own check has no key of its own: "sim.plant: …", not "sim.plant.: …"
                lines = format_errors(err, model)
                problems += [f"{path}{m}" if m.startswith(":") else f"{path}.{m}" for m in lines]
        for key in ("encoders", "sensors"):
            if f"rig.{key}" not in owned and getattr(self.rig, key) is not None:
                problems.append(
                    f"rig.{key}: rig {cls.name} has no such block (its sensors are rig.{cls.sensors_key})"
                )
        problems += _dimension_problems(self, cls)
        problems += _controller_problems(self.controller)
        if problems:
            raise SectionErrors(problems)
        return self

    def to_toml_dict(self) -> dict[str, Any]:
        """The config as plain data (aliases, no None values), e.g. for logging or TOML output."""
        return _drop_none(self.model_dump(by_alias=True, mode="json"))


class SectionErrors(ValueError):
    """Errors found in a rig-owned block, each already one located line (``rig.plant.a4_n_per_v: …``)."""

    def __init__(self, lines: list[str]) -> None:
        super().__init__("; ".join(lines))
        self.lines = lines


def _dimension_problems(cfg: LabConfig, cls: Any) -> list[str]:
    """Blocks whose size follows the rig's axes: one line each, naming the rig, the key and the size."""
    n = len(cls.axes)
    axes = ", ".join(a.name for a in cls.axes)
    out: list[str] = []
    states = f"2n = {2 * n} values, one per state (positions then rates of {axes})"
    checks = (
        ("controller.dla.kdf", len(cfg.controller.dla.kdf), n, f"an {n}×{n} matrix over ({axes})"),
        ("controller.dla.lambda", len(cfg.controller.dla.lambda_), n, f"{n} values, one per axis ({axes})"),
        ("observer.poles", len(cfg.observer.poles), 2 * n, states),
        ("controller.lqr.q_diag", len(cfg.controller.lqr.q_diag), 2 * n, states),
        ("controller.linear.gains", len(cfg.controller.linear.gains), 2 * n, states),
    )
    for key, got, want, what in checks:
        if got != want:
            out.append(f"{key}: has {got} values; rig {cls.name} needs {what}")
    kind = cfg.trajectory.kind
    if kind not in cls.trajectories:
        out.append(
            f"trajectory.kind: {kind!r} is not a trajectory of rig {cls.name} "
            f"(it takes {', '.join(cls.trajectories)})"
        )
    return out


def _controller_problems(controller: ControllerConfig) -> list[str]:
    """``controller.kind`` names a known law, and every plugin table passes the plugin's own model (kept
    as plain data: the law is built from it by ``labd.assembly``)."""
    from controllers import registry

    out: list[str] = []
    try:
        registry.check_kind(controller.kind)
    except ConfigError as err:
        out.append(str(err))
    extra = controller.__pydantic_extra__ or {}
    known = registry.installed_names()
    chosen = None
    if not out and not registry.is_builtin(controller.kind):
        try:
            chosen = registry.plugin_class(controller.kind)
        except ConfigError as err:
            out.append(str(err))
    tables = set(extra) | ({chosen.name} if chosen is not None else set())
    for key in sorted(tables):
        where = f"controller.{key}"
        if chosen is not None and key == chosen.name:
            cls: Any = chosen
        elif key in known and not registry.is_builtin(key):
            try:
                cls = registry.plugin_class(key)
            except ConfigError as err:
                out.append(f"{where}: {err}")
                continue
        else:
            out.append(f"{where}: unknown key")
            continue
        raw = extra.get(key, {})
        if cls.Params is None:
            if raw:
                out.append(f"{where}: plugin {cls.name} takes no parameters (got {', '.join(map(str, raw))})")
            continue
        if not isinstance(raw, Mapping):
            out.append(f"{where}: {_shown(raw)} is not a table of plugin {cls.name}'s parameters")
            continue
        try:
            extra[key] = cls.Params.model_validate(dict(raw)).model_dump(mode="json", by_alias=True)
        except ValidationError as err:
            lines = format_errors(err, cls.Params, described=True)
            out += [f"{where}.{m} (plugin {cls.name})" for m in lines]
    return out


def plugin_params(controller: ControllerConfig, cls: Any) -> Any:
    """The validated parameters of plugin ``cls`` (its Params model; None when it declares none)."""
    if cls.Params is None:
        return None
    raw = (controller.__pydantic_extra__ or {}).get(cls.name, {})
    return cls.Params.model_validate(raw)


def upgrade_logged(raw: Mapping[str, Any]) -> dict[str, Any]:
    """A config as a log of an earlier version recorded it, in today's form (a copy).

    Logs written before rigs had models name the Chapter 3 cart ``rig.model = "lab-cart"`` with
    ``rig.plant.input = "force"``: that is the ``ideal-cart`` rig.
    """
    out = copy.deepcopy(dict(raw))
    rig = out.get("rig")
    if isinstance(rig, dict) and rig.get("model", "lab-cart") == "lab-cart":
        plant = rig.get("plant")
        if isinstance(plant, dict) and plant.get("input") == "force":
            rig["model"] = "ideal-cart"
    return out


def validate_logged_config(raw: Mapping[str, Any], *, where: str = "<logged config>") -> LabConfig:
    """A log's recorded config (:func:`upgrade_logged`, then :func:`validate_config`)."""
    return validate_config(upgrade_logged(raw), where=where)


def backend_setup(config: LabConfig) -> BackendSetup:
    """What a backend may see of the config: the rig's blocks, the tick period, the safety clamp and the
    transports' own sections (``hw.registry.open_backend`` hands it to the backend).
    """
    return BackendSetup(
        rig=config.rig,
        period_s=1.0 / config.loop.rate_hz,
        max_volts=config.safety.max_volts,
        sim=config.sim,
        can=config.can,
    )


def config_dir() -> Path:
    """The directory of the shipped configs: package data of :mod:`labd` (``labd/configs/``).

    Found through :mod:`importlib.resources`, so an installed labd finds them wherever it runs; in a
    checkout the top-level ``configs`` is a link to the same directory.
    """
    return Path(str(resources.files("labd") / "configs"))


#: bytes a config file may take (the shipped ones are a few kB)
CONFIG_MAX_BYTES = 1 << 20


def default_config_path() -> Path:
    return config_dir() / "lab-cart.toml"


def load_config(
    path: str | Path | None = None, overrides: Sequence[str] = (), *, base: Mapping[str, Any] | None = None
) -> LabConfig:
    """Read a TOML config (default: ``configs/lab-cart.toml``), apply ``section.key=value`` overrides.

    Raises :class:`ConfigError` naming the file, key, bad value and expected unit or range.
    """
    elements = [item for item in overrides if is_element_item(item)]
    if elements:  # `key[i]=v` (a study's column names): the whole list, from the config without them
        plain = [item for item in overrides if not is_element_item(item)]
        data = load_config(path, plain, base=base).to_toml_dict()
        return load_config(path, plain + whole_items(elements, data, parse_value), base=base)
    if base is not None:
        raw: dict[str, Any] = _deep_copy(base)
        where = "<config>"
    else:
        cfg_path = Path(path) if path is not None else default_config_path()
        where = str(cfg_path)
        try:
            # a regular file, not a link, FIFO or device, of a bounded size: a name cannot hang or flood it
            raw = tomllib.loads(read_file(cfg_path, max_bytes=CONFIG_MAX_BYTES).decode("utf-8"))
        except UnsafeFileError as err:
            if err.errno == errno.ENOENT:
                raise ConfigError(f"config file {cfg_path} does not exist") from None
            limit = f"a config is a regular file of at most {CONFIG_MAX_BYTES} bytes"
            raise ConfigError(f"config file {cfg_path}: {err} ({limit})") from None
        except OSError as err:
            raise ConfigError(f"config file {cfg_path}: cannot be read: {err.strerror or err}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"config file {cfg_path}: not UTF-8 text") from None
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{cfg_path}: not valid TOML: {err}") from err
    for item in overrides:
        apply_override(raw, item)
    from labd.config.dla_sets import apply_named_set, check_config  # named DLA constants, stability

    config = apply_named_set(validate_config(raw, where=where), overrides)
    return check_config(apply_parameter_sets(config, overrides))


def validate_config(raw: Mapping[str, Any], *, where: str = "<config>") -> LabConfig:
    """Validate plain data as a :class:`LabConfig`, turning pydantic's errors into one ConfigError."""
    try:
        return LabConfig.model_validate(raw)
    except ValidationError as err:
        raise ConfigError(f"{where}: " + "; ".join(format_errors(err, LabConfig))) from err


def parse_value(text: str) -> Any:
    """An override's value: TOML (a number, bool, string, array), else the bare word itself."""
    try:
        return tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()  # a bare word such as lqr or /tmp/x.toml


def apply_override(raw: dict[str, Any], item: str) -> None:
    """Apply one ``section.key=value`` override to raw config data; the value is parsed as TOML."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {item!r} is not of the form section.key=value")
    value = parse_value(text)
    if isinstance(value, int) and _NON_DECIMAL.match(text.strip()) and _is_quantity(key.split(".")):
        # TOML reads 0x10 as 16: for a frame id that is meant, for a rate or a mass it is a slip
        raise ConfigError(
            f"{key}: {text.strip()[:60]} is a {_RADIX[text.strip().lstrip('+-')[1].lower()]} integer; "
            f"a quantity with a unit is written in decimal ({value})"
        )
    node = raw
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {item!r}: {part} is a value, not a section")
        node = child
    node[parts[-1]] = value


_NON_DECIMAL = re.compile(r"[+-]?0[xXoObB]")
_RADIX = {"x": "hexadecimal", "o": "octal", "b": "binary"}


def _is_quantity(parts: list[str]) -> bool:
    """Whether ``section.key`` names a float field (a physical quantity) of :class:`LabConfig`."""
    model: Any = LabConfig
    for part in parts[:-1]:
        field = model.model_fields.get(part)
        model = field.annotation if field is not None else None
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return False  # a rig-owned block (validated later by the rig's own models) or no such key
    field = model.model_fields.get(parts[-1])
    return field is not None and field.annotation in (float, float | None)


def format_errors(err: ValidationError, model: type[BaseModel], *, described: bool = False) -> list[str]:
    """Readable one-line messages: ``sim.friction.static_pos_n: -1.0 is not >= 0 (newtons)``.

    ``described``: a field without a recorded unit shows its description (a plugin's own model)."""
    out: list[str] = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        unit = _unit_at(model, e["loc"], described)
        kind = e["type"]
        ctx = e.get("ctx", {})
        value = e.get("input")
        if kind == "extra_forbidden":
            out.append(f"{loc}: unknown key")
            continue
        if kind == "missing":
            out.append(f"{loc}: missing")
            continue
        bound = {
            "greater_than_equal": ">= {ge}",
            "greater_than": "> {gt}",
            "less_than_equal": "<= {le}",
            "less_than": "< {lt}",
        }.get(kind)
        if bound is not None:
            text = f"{_shown(value)} is not {bound.format(**{k: _num(v) for k, v in ctx.items()})}"
        elif kind == "value_error" and isinstance(ctx.get("error"), SectionErrors):
            out += ctx["error"].lines
            continue
        elif kind in {"value_error", "assertion_error"}:
            text = str(ctx.get("error", e["msg"]))
        else:
            text = f"{_shown(value)}: {e['msg'][0].lower()}{e['msg'][1:]}"
        out.append(f"{loc}: {text}" + (f" ({unit})" if unit else ""))
    return out


def _unit_at(model: type[BaseModel], loc: tuple[Any, ...], described: bool = False) -> str | None:
    """Walk the schema along an error location and return the field's recorded unit."""
    current: Any = model
    unit: str | None = None
    for part in loc:
        if not (isinstance(current, type) and issubclass(current, BaseModel)) or not isinstance(part, str):
            return unit
        field = current.model_fields.get(part)
        if field is None:
            field = next((f for f in current.model_fields.values() if f.alias == part), None)
        if field is None:
            return None
        extra = field.json_schema_extra
        unit = extra.get("unit") if isinstance(extra, dict) else None  # type: ignore[assignment]
        if unit is None and described:
            unit = field.description
        current = field.annotation
    return unit


def _shown(value: Any, limit: int = 60) -> str:
    """A bad value as the message shows it: its repr, cut short (an error never echoes a whole input)."""
    text = repr(value).encode("utf-8", "backslashreplace").decode("utf-8")
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _num(v: Any) -> Any:
    """Bounds as people write them: 0 rather than 0.0."""
    return f"{v:g}" if isinstance(v, float) else v


def _drop_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _drop_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_drop_none(v) for v in obj]
    return obj


def _deep_copy(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {k: _deep_copy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_deep_copy(v) for v in obj]
    return obj
