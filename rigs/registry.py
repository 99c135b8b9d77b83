"""Rig models by name: the built-ins plus third parties' from the ``labd.rigs`` entry-point group.

Like the backends (``hw.registry``), modules are imported lazily, so a broken plugin fails with a clear
error only when its rig is asked for, and ``labd rigs`` still lists the others.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from labd.errors import ConfigError
from rigs.base import RigModel

ENTRY_POINT_GROUP = "labd.rigs"

#: name -> "module:Class" of the rigs shipped with labd
BUILTIN_RIGS: dict[str, str] = {
    "lab-cart": "rigs.cart:LabCartRig",
    "ideal-cart": "rigs.cart:IdealCartRig",
    "ball-beam": "rigs.ball_beam:BallBeamRig",
    "rolling-wheel": "rigs.rolling_wheel:RollingWheelRig",
}


def _entry_point_rigs() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_rigs() -> list[str]:
    """Every rig name :func:`rig_class` accepts."""
    return sorted({**_entry_point_rigs(), **BUILTIN_RIGS})


def rig_class(name: str) -> type[RigModel]:
    """The rig model class registered under ``name``."""
    target = BUILTIN_RIGS.get(name) or _entry_point_rigs().get(name)
    if target is None:
        raise ConfigError(f"rig.model: unknown rig {name!r}; available: {', '.join(available_rigs())}")
    module_name, _, attr = target.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"rig.model: rig {name!r} ({target}) cannot be loaded: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, RigModel)):
        raise ConfigError(f"rig.model: rig {name!r} ({target}) is not a rigs.base.RigModel")
    return cls
