"""System identification defaults (``[sysid]``) and which parameter sets the rig and the simulator use
(``[params]``).

A parameter set is a TOML file written by a fit (``labd sysid step|friction|fit``) in ``params.dir``.
:func:`labd.config.paramsets.apply_parameter_sets` — called by :func:`labd.config.load_config` —
copies a set's values into ``rig.plant`` / ``antistiction`` (for ``params.rig``) or ``sim.plant`` /
``sim.friction`` (for ``params.sim``) and records the set's name in ``params.rig_applied`` /
``params.sim_applied``, so every run log (which stores the config) says which set it ran with.
"""

from __future__ import annotations

import errno
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field

from labd.core.errors import ConfigError, UnsafeFileError
from labd.core.safefiles import read_file
from labd.core.section import Section, q

#: a step of the series, DAQ volts (bounded like safety.max_volts)
StepVolts = Annotated[float, Field(ge=-100, le=100)]

#: file in params.dir naming the current set (written by ``labd params use``)
CURRENT_FILE = "CURRENT"
#: what ``params.*_applied`` says when no set applies
NO_SET = "none"

#: set table -> key -> the config keys it sets, for the controller's side and the simulator's side
RIG_TARGETS: dict[str, dict[str, str]] = {
    "plant": {k: f"rig.plant.{k}" for k in ("a2_kg", "a3_ns_per_m", "a4_n_per_v")},
    "friction": {
        k: f"antistiction.{k}" for k in ("coulomb_pos_n", "coulomb_neg_n", "static_pos_n", "static_neg_n")
    },
    # a controller set (`labd tune`, docs/sweeps.md): the DLA constants, observer poles, dead band
    "dla": {
        k: f"controller.dla.{k}"
        for k in ("lambda", "kdf", "gamma", "alpha1", "beta", "integral_gain_per_s", "integral_clamp_m")
    },
    "observer": {"poles": "observer.poles"},
    "antistiction": {"deadband_mps": "antistiction.deadband_mps"},
}
SIM_TARGETS: dict[str, dict[str, str]] = {
    "plant": {k: f"sim.plant.{k}" for k in ("a2_kg", "a3_ns_per_m", "a4_n_per_v")},
    "friction": {
        k: f"sim.friction.{k}" for k in ("coulomb_pos_n", "coulomb_neg_n", "static_pos_n", "static_neg_n")
    },
}


class StepTestConfig(Section):
    """Defaults of ``labd sysid step``: voltage steps on blocks, thesis (5.27)–(5.28)."""

    volts: list[StepVolts] = q(
        [1.0, 2.0, 3.0, 4.0],
        "DAQ volts; ×3 at the motor, i.e. the thesis's 3, 6, 9 and 12 V steps",
    )
    directions: Literal["both", "forward", "backward"] = q(
        "both", "'both' runs each step forward then backward (identifies friction per direction)"
    )
    duration_each_s: float = q(3.0, "s per step (≥ ~5·A2/A3 to reach steady state)", gt=0, le=3600)
    rest_s: float = q(2.0, "s at 0 V after each step (the cart must stop)", gt=0, le=3600)
    lead_in_s: float = q(0.5, "s at 0 V before the first step", gt=0, le=3600)
    repeat: int = q(1, "times the series runs", ge=1, le=1000)
    steady_window_s: float = q(0.5, "s at the end of each step taken as steady state", gt=0, le=3600)
    steady_tolerance: float = q(0.01, "relative velocity change allowed across the steady window", gt=0, lt=1)


class FrictionTestConfig(Section):
    """Defaults of ``labd sysid friction``: slow ramps up and down in each direction, on blocks."""

    peak_volts: float = q(2.0, "DAQ volts at the top of each ramp", gt=0, le=100)
    ramp_s: float = q(8.0, "s from 0 V to the peak (and again back down)", gt=0, le=3600)
    rest_s: float = q(2.0, "s at 0 V between ramps", gt=0, le=3600)
    repeat: int = q(1, "times each direction is ramped", ge=1, le=1000)


class SysidConfig(Section):
    """System identification on blocks."""

    step: StepTestConfig = StepTestConfig()
    friction: FrictionTestConfig = FrictionTestConfig()
    plots: bool = q(True, "bool: write PNG plots beside the parameter set")


class ParamsConfig(Section):
    """Where parameter sets live, and which one the controller and the simulator use."""

    dir: str = q("params", "directory of parameter-set TOML files")
    rig: str = q(
        "current",
        "set for the controller (rig.plant, antistiction): a name, 'current' (the one `labd params use` "
        "chose, if any) or '' (the config's own values)",
    )
    sim: str = q("", "set for the simulator's true plant (sim.plant, sim.friction): a name, 'current' or ''")
    rig_applied: str = q("", "text: the set applied to rig.plant/antistiction, or 'none' (filled in by labd)")
    sim_applied: str = q("", "text: the set applied to sim.plant/sim.friction, or 'none' (filled in by labd)")


def read_current(params_dir: Path) -> str:
    """The name ``labd params use`` made current in ``params_dir`` ('' if none)."""
    try:
        return (params_dir / CURRENT_FILE).read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        return ""


def set_path(params_dir: Path, name: str) -> Path:
    return params_dir / f"{name}.toml"


#: bytes a parameter set file may take (one is well under a kilobyte)
SET_MAX_BYTES = 1 << 20


def read_set(params_dir: Path, name: str) -> dict[str, Any]:
    """A parameter set's TOML content. Raises ConfigError naming the file."""
    path = set_path(params_dir, name)
    try:
        # a regular file in params.dir, no link followed, never waited on (a FIFO), of bounded size
        data = tomllib.loads(read_file(path, max_bytes=SET_MAX_BYTES).decode("utf-8"))
    except UnsafeFileError as err:
        if err.errno == errno.ENOENT:
            missing = f"parameter set {name!r}: {path} does not exist (see `labd params list`)"
            raise ConfigError(missing) from None
        raise ConfigError(f"parameter set {name!r}: {path}: {err} (a regular file of at most "
                          f"{SET_MAX_BYTES} bytes)") from None  # fmt: skip
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"parameter set {name!r}: {path} cannot be read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"parameter set {name!r}: {path} is not valid TOML: {err}") from err
    if not isinstance(data.get("set"), dict):
        raise ConfigError(f"parameter set {name!r}: {path} has no [set] table: not a labd parameter set")
    return data
