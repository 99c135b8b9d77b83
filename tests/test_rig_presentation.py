"""How each shipped rig's runs are shown — the dashboard's overview panels and the run summary's maxima —
comes from the application (labd/rigview.py, labd/runfigures.py), not from the rig package.

Oracles: the panels' fields exist in the rig's tick schema and are the ones docs/rigs.md and
docs/dashboard.md name; each summary maximum is the largest magnitude of its field in the run's own log.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from labd.config import config_dir, load_config
from labd.loopproc import run_in_process
from labd.rigview import plots
from labd.runs import RunSpec
from logs.reader import open_log
from rigs.registry import rig_class
from rigs.schema import sim_fields, tick_schema

#: the panels as the dashboard has always drawn them: (title, fields, unit, scale)
PANELS = {
    "lab-cart": [
        ("cart position", ("x_m", "x_d_m"), "mm", 1000.0),
        ("pendulum angle", ("theta_rad", "theta_d_rad"), "mrad", 1000.0),
        ("command", ("volts_applied", "volts_antistiction"), "V", 1.0),
        ("sliding vector ‖s‖ and the Lemma 2.1 bound", ("s_norm", "bound_b"), "—", 1.0),
    ],
    "ideal-cart": [
        ("cart position", ("x_m", "x_d_m"), "mm", 1000.0),
        ("pendulum angle", ("theta_rad", "theta_d_rad"), "mrad", 1000.0),
        ("command", ("force_n_applied", "force_n_antistiction"), "N", 1.0),
        ("sliding vector ‖s‖ and the Lemma 2.1 bound", ("s_norm", "bound_b"), "—", 1.0),
    ],
    "ball-beam": [
        ("ball position", ("r_m", "r_d_m"), "mm", 1000.0),
        ("beam angle and its generated θ_d", ("theta_rad", "theta_d_rad"), "mrad", 1000.0),
        ("beam torque", ("torque_nm_applied", "torque_nm_law"), "N·m", 1.0),
        ("sliding vector ‖s‖ and the Lemma 2.1 bound", ("s_norm", "bound_b"), "—", 1.0),
    ],
}

#: config → the summary's maxima and the log field each is the largest |·| of (the cart's legacy names)
MAXIMA = {
    "lab-cart.toml": {"max_abs_pendulum_rad": "theta_rad", "max_abs_volts": "volts_applied"},
    "chapter3-cart.toml": {"max_abs_pendulum_rad": "theta_rad", "max_abs_force_n": "force_n_applied"},
    "ball-beam.toml": {
        "max_abs_theta_rad": "theta_rad",
        "max_abs_r_m": "r_m",
        "max_abs_torque_nm": "torque_nm_applied",
    },
}


@pytest.mark.parametrize("name", sorted(PANELS))
def test_a_shipped_rigs_panels_are_the_dashboards_and_its_fields_are_logged(name: str) -> None:
    cls = rig_class(name)
    rig = cls(cls.plant_model())
    got = [(p.title, p.fields, p.unit, p.scale) for p in plots(rig)]
    assert got == PANELS[name]
    schema = tick_schema(rig, sim=sim_fields(rig))
    dla = {"s_norm", "bound_b"}  # the DLA's declared record fields (controllers.laws), not the rig's
    assert {f for p in got for f in p[1]} <= set(schema.names) | dla


def test_the_rolling_wheel_gets_the_default_panels_from_its_axes_and_inputs() -> None:
    cls = rig_class("rolling-wheel")
    rig = cls(cls.plant_model())
    got = plots(rig)
    assert [p.fields for p in got] == [
        *((a.position_field, a.desired_fields[0]) for a in rig.axes),
        tuple(f"{u.name}_applied" for u in rig.inputs),
    ]
    assert set(tick_schema(rig, sim=sim_fields(rig)).names) >= {f for p in got for f in p.fields}


@pytest.mark.parametrize("config", sorted(MAXIMA))
def test_a_runs_maxima_are_its_logs(config: str, tmp_path: Path) -> None:
    cfg = load_config(str(config_dir() / config))
    result = run_in_process(cfg, RunSpec(duration_s=1.0, realtime=False, out=tmp_path / "run.mcap"))
    s = result.summary
    ticks = open_log(tmp_path / "run.mcap").ticks()
    assert {k for k in s if k.startswith("max_abs_") and "tracking" not in k} == set(MAXIMA[config])
    for key, field in MAXIMA[config].items():
        assert s[key] == float(np.max(np.abs(ticks[field]))), key
