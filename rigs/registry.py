"""Rig models by name: the built-ins plus third parties' from the ``labd.rigs`` entry-point group
(:class:`labd.core.registry.Registry`, as the backends' ``hw.registry``)."""

from __future__ import annotations

from labd.core.registry import Registry
from rigs.base import RigModel

ENTRY_POINT_GROUP = "labd.rigs"

#: name -> "module:Class" of the rigs shipped with labd
BUILTIN_RIGS: dict[str, str] = {
    "lab-cart": "rigs.cart:LabCartRig",
    "ideal-cart": "rigs.cart:IdealCartRig",
    "ball-beam": "rigs.ball_beam:BallBeamRig",
    "rolling-wheel": "rigs.rolling_wheel:RollingWheelRig",
}

RIGS: Registry[RigModel] = Registry(
    "rig", ENTRY_POINT_GROUP, BUILTIN_RIGS, "rigs.base:RigModel", key="rig.model"
)


def available_rigs() -> list[str]:
    """Every rig name :func:`rig_class` accepts."""
    return RIGS.names()


def rig_class(name: str) -> type[RigModel]:
    """The rig model class registered under ``name``."""
    return RIGS.get(name)
