"""Applying parameter sets to a whole configuration (``[params]``, see :mod:`sysid.config`).

A set written by a fit sets values in several sections (``rig.plant``, ``antistiction``, the DLA
constants, ``sim.plant`` …), so applying one is the application's composition, not the fits'.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labd.core.errors import ConfigError
from sysid.config import NO_SET, RIG_TARGETS, SIM_TARGETS, read_current, read_set, set_path

if TYPE_CHECKING:
    from labd.config import LabConfig


def apply_parameter_sets(config: LabConfig, overrides: Sequence[str] = ()) -> LabConfig:
    """The config with the parameter sets named in ``[params]`` applied (explicit ``--set`` keys win).

    Resolved once: ``params.rig_applied``/``sim_applied`` record the outcome (a set's name, or
    ``"none"``), and a config that carries them (a run's config derived from a resolved one) is left
    alone, so its overrides stand and a later ``labd params use`` does not change a running process.
    An explicit ``--set params.rig=…`` resolves again.
    """
    from labd.config import validate_config

    params_dir = Path(config.params.dir)
    explicit = {item.partition("=")[0].strip() for item in overrides}
    updates: dict[str, Any] = {}
    for side, requested, applied, targets in (
        ("rig", config.params.rig, config.params.rig_applied, RIG_TARGETS),
        ("sim", config.params.sim, config.params.sim_applied, SIM_TARGETS),
    ):
        if applied and f"params.{side}" not in explicit:
            continue  # resolved once already (this config is a copy of a resolved one): keep it
        name = read_current(params_dir) if requested == "current" else requested
        if not name:
            updates[f"params.{side}_applied"] = NO_SET
            continue
        try:
            data = read_set(params_dir, name)
        except ConfigError as err:
            raise ConfigError(f"params.{side}: {err}") from err
        for table, keys in targets.items():
            values = data.get(table, {})
            for key, target in keys.items():
                if key in values and target not in explicit:
                    updates[target] = values[key]
        source_key = "rig.plant.source" if side == "rig" else "sim.plant.source"
        if source_key not in explicit and ("plant" in data or "friction" in data):
            updates[source_key] = f"parameter set {name} ({set_path(params_dir, name)})"
        if "friction" in data and side == "rig" and "antistiction.source" not in explicit:
            updates["antistiction.source"] = f"parameter set {name}"
        if "dla" in data and side == "rig" and "controller.dla.source" not in explicit:
            updates["controller.dla.source"] = f"parameter set {name}"
        if "friction" in data and side == "sim" and "sim.friction.source" not in explicit:
            updates["sim.friction.source"] = f"parameter set {name}"
        updates[f"params.{side}_applied"] = name
    if not updates:
        return config
    raw = config.to_toml_dict()
    for dotted, value in updates.items():
        node = raw
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return validate_config(raw, where=f"parameter sets in {params_dir}")
