"""Named sets of DLA constants (``controller.dla.constants``) and the linearised-stability check.

A set is a parameter set (:mod:`sysid.paramsets`) of kind ``dla``: ``[dla]`` holds Λ, K_Df, γ, α₁, β
and the integral keys, ``[fit]`` the linearised poles it was chosen for, ``[provenance]`` the search.
``labd tune-linear`` writes them into ``params.dir``; labd ships ``thesis`` (Table 5.2) and the tuned
lab-cart set beside its configs (``configs/dla/``). A set in ``params.dir`` wins over a shipped one of
the same name. Selecting one replaces the config's own constants; ``--set controller.dla.KEY=…`` wins.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labd.core.errors import ConfigError

if TYPE_CHECKING:
    from labd.config import LabConfig

KIND = "dla"
#: the [dla] keys a set holds (the config's names)
KEYS = ("lambda", "kdf", "gamma", "alpha1", "beta", "integral_gain_per_s", "integral_clamp_m")


def shipped_dir() -> Path:
    from labd.config import config_dir

    return config_dir() / "dla"


def find_set(name: str, params_dir: Path) -> tuple[Path, dict[str, Any]]:
    """(path, content) of the set ``name``: ``params.dir`` first, then the shipped sets."""
    for directory in (params_dir, shipped_dir()):
        path = directory / f"{name}.toml"
        if path.is_file():
            try:
                data = tomllib.loads(path.read_text(encoding="utf-8"))
            except tomllib.TOMLDecodeError as err:
                raise ConfigError(f"controller.dla.constants: {path} is not valid TOML: {err}") from None
            if not isinstance(data.get("dla"), dict):
                raise ConfigError(f"controller.dla.constants: {path} has no [dla] table: not a DLA set")
            return path, data
    known = sorted({p.stem for d in (params_dir, shipped_dir()) if d.is_dir() for p in d.glob("*.toml")})
    raise ConfigError(
        f"controller.dla.constants: {name!r} is no set in {params_dir} or the shipped ones "
        f"({', '.join(known) or 'none'}; `labd tune-linear` writes one)"
    )


def apply_named_set(config: LabConfig, overrides: Sequence[str] = ()) -> LabConfig:
    """``config`` with its named DLA set applied (explicit ``--set`` keys win). Runs before the
    ``params.rig`` parameter sets, so a set chosen with ``labd params use`` wins over the config's."""
    from labd.config import validate_config

    dla = config.controller.dla
    explicit = {item.partition("=")[0].strip() for item in overrides}
    name = dla.constants
    if not name or (dla.constants_applied == name and "controller.dla.constants" not in explicit):
        return config
    path, data = find_set(name, Path(config.params.dir))
    raw = config.to_toml_dict()
    node = raw["controller"]["dla"]
    for key in KEYS:
        if key in data["dla"] and f"controller.dla.{key}" not in explicit:
            node[key] = data["dla"][key]
    if "controller.dla.source" not in explicit:
        node["source"] = f"parameter set {name} ({path})"
    node["constants_applied"] = name
    return validate_config(raw, where=f"controller.dla.constants = {name!r} ({path})")


def check_config(config: LabConfig) -> LabConfig:
    """``config`` if its DLA constants give a stable linearised loop (``controller.kind = "dla"``)."""
    if config.controller.kind == "dla":
        check(config)
    return config


def check(config: LabConfig) -> None:
    """Refuse constants whose linearised closed loop has an eigenvalue with Re ≥ 0 (docs/tuning.md)."""
    key = json.dumps(
        [
            config.rig.model,
            config.rig.plant.model_dump(mode="json"),
            config.controller.dla.model_dump(mode="json"),
            config.loop.rate_hz,
        ],
        sort_keys=True,
        default=str,
    )
    problem = _problem(key, config)
    if problem:
        raise ConfigError(problem)


_CACHE: dict[str, str] = {}

#: the source the verdict depends on (labd.core.memo): the laws, the integral action, the rigs' models
_CHECK_CODE = ("controllers", "rigs", "labd/config/dla_sets.py")


def _problem(key: str, config: LabConfig) -> str:
    """'' or the refusal, cached per rig, plant, constants and rate: configs are validated often, in
    this process and in every command (on disk, labd.core.memo: the linearisation loads scipy and the
    law's compiled kernels, most of a fast run's start)."""
    if key in _CACHE:
        return _CACHE[key]
    from labd.core.memo import remembered

    problem = remembered("dla-check", key, lambda: _linearised_problem(config), code=_CHECK_CODE)
    if len(_CACHE) > 512:
        _CACHE.clear()
    _CACHE[key] = problem
    return problem


def _linearised_problem(config: LabConfig) -> str:
    from controllers.linear_tuning import check_stable
    from labd.core.errors import ControllerFault
    from rigs.base import check_rig
    from rigs.registry import rig_class

    period_s = 1.0 / config.loop.rate_hz
    if not 1e-6 <= period_s <= 1.0:
        return ""  # no loop to linearise at such a rate: [loop] and the run refuse it, not this check
    try:
        rig = rig_class(config.rig.model)(config.rig.plant)
        check_rig(rig)
        check_stable(rig, config.controller.dla, period_s, strict=False)
    except ConfigError as err:
        return str(err)
    except (ControllerFault, ValueError, ArithmeticError):
        pass  # not linearisable at the operating point (a rig's singular rest): no verdict
    return ""


def constants_table(dla: Any) -> dict[str, Any]:
    """The ``[dla]`` table of a set: the config's keys and values."""
    return {
        "lambda": [float(v) for v in dla.lambda_],
        "kdf": [[float(v) for v in row] for row in dla.kdf],
        "gamma": float(dla.gamma),
        "alpha1": float(dla.alpha1),
        "beta": float(dla.beta),
        "integral_gain_per_s": float(dla.integral_gain_per_s),
        "integral_clamp_m": float(dla.integral_clamp_m),
    }


def poles_table(loop: Any) -> dict[str, Any]:
    """The linearised figures a set records: poles (re, im), damping, gains, in the loop's order."""
    return {
        "poles_re_per_s": [float(p.real) for p in loop.poles_per_s],
        "poles_im_per_s": [float(p.imag) for p in loop.poles_per_s],
        "damping": [float(z) for z in loop.damping],
        "gain_states": list(loop.gain_names),
        "gains": [[float(g) for g in row] for row in loop.gains],
        "slowest_re_per_s": float(loop.poles_per_s[0].real),
    }


def write_dla_set(
    directory: Path,
    *,
    dla: Any,
    loop: Any,
    method: str,
    fit: dict[str, Any],
    provenance: dict[str, Any],
    name: str | None = None,
    notes: Sequence[str] = (),
) -> Path:
    """A new versioned set of kind ``dla`` (``dla-v<NNN>`` unless named; never overwritten)."""
    from sysid.paramsets import write_set

    return write_set(
        directory,
        kind=KIND,
        method=method,
        plant=None,
        friction=None,
        fit={**poles_table(loop), **fit},
        provenance=provenance,
        name=name,
        notes=notes,
        tables={"dla": constants_table(dla)},
    )
