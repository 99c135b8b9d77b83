"""A fourth rig written out of tree (examples/rigs: a gantry crane) and loaded through the ``labd.rigs``
entry point: described, simulated and run through the product path like the rigs labd ships.

Oracles: the swing frequency of a pendulum hanging from a free trolley, ω² = g (M_t + m) / (M_t l)
(the linearised (2.1) with the trolley unforced and undamped), and the trajectory's own target.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from plugin_support import EXAMPLE_RIGS, example_rigs_installed

from labd.config import backend_setup, load_config
from logs.reader import open_log
from rigs.base import check_rig
from rigs.registry import available_rigs, rig_class

CONFIG = EXAMPLE_RIGS / "gantry-crane.toml"


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    with example_rigs_installed(tmp_path_factory.mktemp("rigs")) as target:
        yield target


def test_the_plugin_rig_is_found_by_name_and_is_consistent(site: Path) -> None:
    assert "gantry-crane" in available_rigs()
    cls = rig_class("gantry-crane")
    assert cls.__module__ == "labd_example_rigs.crane"
    rig = cls()
    check_rig(rig)  # the same checks as the built-in rigs'
    assert [a.name for a in rig.axes] == ["x", "theta"] and rig.specified == ("x",)


def test_its_simulator_swings_at_the_pendulum_on_a_free_trolleys_frequency(site: Path) -> None:
    from hw.sim_base import open_sim

    cfg = load_config(
        CONFIG,
        [
            "sim.plant.trolley_damping_ns_per_m=0.0",
            "sim.initial.theta_rad=0.02",
            "sim.exact_states=true",
        ],
    )
    sim = open_sim(cfg.rig, cfg.sim, period_s=1e-3)
    assert type(sim).__name__ == "RigSimBackend"  # the generic rigid-body plant on the rig's (2.1)
    sim.configure(period_s=1e-3)
    sim.arm()
    theta = []
    for _ in range(4000):
        sim.read()
        sim.write([0.0])
        theta.append(float(sim.true_state[1]))
    sim.close()
    p = cfg.sim.plant
    omega = math.sqrt(
        p.gravity_mps2 * (p.trolley_mass_kg + p.load_mass_kg) / (p.trolley_mass_kg * p.cable_length_m)
    )
    th = np.asarray(theta)
    ups = np.flatnonzero((th[:-1] < 0) & (th[1:] >= 0))  # upward zero crossings, one per period
    period = float(np.mean(np.diff(ups))) * 1e-3
    assert period == pytest.approx(2 * math.pi / omega, rel=2e-3)


def test_a_run_through_the_product_path_moves_the_load_to_the_target(site: Path, tmp_path: Path) -> None:
    out = tmp_path / "crane.mcap"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(
        [sys.executable, "-m", "labd.cli", "run", "trajectory", "--config", str(CONFIG), "--fast",
         "--json", "--out", str(out)],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    ticks = open_log(out).ticks()
    x, theta = ticks["x_m"], ticks["theta_rad"]
    cfg = load_config(CONFIG)
    assert len(x) == round(cfg.loop.duration_s * cfg.loop.rate_hz)
    tail = slice(-round(0.5 * cfg.loop.rate_hz), None)  # the last half second, the move long done
    assert float(np.max(np.abs(x[tail] - cfg.trajectory.target_m))) < 0.01
    assert float(np.max(np.abs(theta))) < cfg.safety.limits["theta"] / 2
    assert backend_setup(cfg).rig.model == "gantry-crane"
    # the plugin writes no presentation code: its summary's maxima are the defaults, named after its
    # fields, and each is the log's own largest magnitude
    summary = json.loads(done.stdout)
    maxima = {k for k in summary if k.startswith("max_abs_") and "tracking" not in k}
    assert maxima == {"max_abs_x_m", "max_abs_theta_rad", "max_abs_force_n"}
    for field in ("x_m", "theta_rad"):
        assert summary[f"max_abs_{field}"] == float(np.max(np.abs(ticks[field])))
    assert summary["max_abs_force_n"] == float(np.max(np.abs(ticks["force_n_applied"])))


def test_the_plugin_rig_gets_the_default_panels_from_its_description(site: Path) -> None:
    from labd.rigview import plots
    from rigs.schema import sim_fields, tick_schema

    rig = rig_class("gantry-crane")()
    panels = [(p.title, p.fields, p.unit) for p in plots(rig)]
    assert panels == [
        ("trolley position", ("x_m", "x_d_m"), "m"),
        ("load swing from hanging down", ("theta_rad", "theta_d_rad"), "rad"),
        ("command", ("force_n_applied",), "N"),
    ]
    assert {f for p in panels for f in p[1]} <= set(tick_schema(rig, sim=sim_fields(rig)).names)
