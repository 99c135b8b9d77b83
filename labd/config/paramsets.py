"""Applying parameter sets to a whole configuration (``[params]``, see :mod:`sysid.config`).

A set written by a fit sets values in several sections (``rig.plant``, ``antistiction``, the DLA
constants, ``sim.plant`` …), so applying one is the application's composition, not the fits'.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labd.errors import ConfigError
from sysid.config import NO_SET, read_current, read_set, set_path

if TYPE_CHECKING:
    from labd.config import LabConfig

#: set table -> key -> the config keys it sets, for the controller's side and the simulator's side
_RIG_TARGETS: dict[str, dict[str, str]] = {
    "plant": {k: f"rig.plant.{k}" for k in ("a2_kg", "a3_ns_per_m", "a4_n_per_v")},
    "friction": {
        k: f"antistiction.{k}" for k in ("coulomb_pos_n", "coulomb_neg_n", "static_pos_n", "static_neg_n")
    },
    # a controller set (`labd tune`, docs/sweeps.md): the DLA constants, observer poles, dead band
    "dla": {k: f"controller.dla.{k}" for k in ("lambda", "kdf", "gamma", "alpha1", "beta")},
    "observer": {"poles": "observer.poles"},
    "antistiction": {"deadband_mps": "antistiction.deadband_mps"},
}
_SIM_TARGETS: dict[str, dict[str, str]] = {
    "plant": {k: f"sim.plant.{k}" for k in ("a2_kg", "a3_ns_per_m", "a4_n_per_v")},
    "friction": {
        k: f"sim.friction.{k}" for k in ("coulomb_pos_n", "coulomb_neg_n", "static_pos_n", "static_neg_n")
    },
}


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
        ("rig", config.params.rig, config.params.rig_applied, _RIG_TARGETS),
        ("sim", config.params.sim, config.params.sim_applied, _SIM_TARGETS),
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
