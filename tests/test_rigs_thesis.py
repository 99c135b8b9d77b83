"""The ball and beam (Chapter 3) and the rolling wheel (Chapter 4) through the product: configs, the loop,
the simulator, MCAP logs, replay — and what the thesis reports, from the runs' own logs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rig_closed_loop import run

from labd.config import config_dir, load_config
from labd.core.errors import ConfigError, TrajectoryError
from labd.loopproc import run_in_process
from labd.replay import rerun
from labd.runs import RunSpec, RunState
from logs.reader import open_log
from rigs.ball_beam import BallBeamPlant, BallBeamRig, BallCosineTrajectory, thesis_law

BALL = config_dir() / "ball-beam.toml"


def _run(tmp_path: Path, cfg_path: Path, name: str, *overrides: str, **spec: object) -> np.ndarray:
    cfg = load_config(cfg_path, overrides=list(overrides))
    result = run_in_process(cfg, RunSpec(realtime=False, out=tmp_path / f"{name}.mcap", **spec))  # type: ignore[arg-type]
    assert result.state is RunState.DONE, result.summary.get("faults")
    return open_log(tmp_path / f"{name}.mcap").ticks()


def test_ball_and_beam_through_labd_is_the_direct_closed_loop_tick_for_tick(tmp_path: Path) -> None:
    """2 s of the shipped ball-beam config through the product (config, loop, simulator, MCAP log) are
    the direct closed loop of test_rig_ball_beam.py tick for tick — the loop whose 60 s run reproduces
    Table 3.4 and the tracking there — and the log shows Table 3.4's start: δ, c1, c2 = c4."""
    ticks = _run(tmp_path, BALL, "ball", duration_s=2.0)
    assert len(ticks) == 2000 and ticks.dtype.names is not None and "torque_nm_applied" in ticks.dtype.names
    law, traj = thesis_law(BallBeamPlant()), BallCosineTrajectory(0.1, 0.3)

    def control(t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        r_d = traj.sample(t)
        return law.step(q, dq, [r_d[0]], [r_d[1]], [r_d[2]], 1e-3).command

    direct = run(BallBeamRig(BallBeamPlant()), control, np.array([0.0, 0.1]), np.zeros(2), 2.0, 1000.0)
    np.testing.assert_allclose(ticks["t_ns"] * 1e-9, direct.t_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ticks["theta_rad"], direct.q[:, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ticks["r_m"], direct.q[:, 1], rtol=0, atol=1e-15)
    # the same torque on every tick but the last, which commands 0 N·m as every run's last tick does
    np.testing.assert_allclose(ticks["torque_nm_applied"][:-1], direct.u[:-1, 0], rtol=0, atol=1e-12)
    assert ticks["torque_nm_applied"][-1] == 0.0
    i = int(np.argmax(ticks["bound_delta"]))
    assert ticks["bound_delta"][i] == pytest.approx(0.3917, rel=5e-3)
    assert 0.005 < ticks["t_ns"][i] * 1e-9 < 0.05  # δ peaks just after the start
    assert ticks["bound_c1"][0] == pytest.approx(3.9618, rel=5e-3)
    assert ticks["bound_c2"][i] == pytest.approx(607.0432, rel=1e-3)
    assert rerun(open_log(tmp_path / "ball.mcap")).exact


@pytest.mark.slow
def test_ball_and_beam_with_its_sensors_and_the_observer(tmp_path: Path) -> None:
    """The encoder and the 12-bit analog channel through the shipped observer (the EKF, docs/rigs.md), 8 s;
    the log reruns bit-exactly through it, and its plots are the rig's."""
    from logs.plots import write_run_plots

    ticks = _run(tmp_path, BALL, "ball-sensors", "sim.exact_states=false", duration_s=8.0)
    err = ticks["r_m"] - ticks["r_d_m"]
    assert float(np.sqrt(np.mean(err**2))) < 1e-3  # 0.49 mm over 60 s; the Luenberger observer 2.5 mm
    assert np.all(ticks["ball_counts"] >= 0) and np.all(ticks["ball_counts"] <= 4095)
    assert np.any(ticks["r_hat_m"] != ticks["r_m"])  # the observer, not the exact state
    log = open_log(tmp_path / "ball-sensors.mcap")
    assert rerun(log).exact
    names = sorted(p.name for p in write_run_plots(log, tmp_path / "plots"))
    assert names == ["ball.png", "beam.png", "lateness.png", "sliding.png", "torque_nm.png"]
    # the Lemma 2.1 bound the sliding plot draws holds once the start's transient has passed
    late = ticks["t_ns"] > 1e9
    assert np.all(ticks["s_norm"][late] <= ticks["bound_b"][late])


def test_a_ball_path_off_the_beam_is_refused_naming_the_limit() -> None:
    cfg = load_config(BALL, overrides=["trajectory.amplitude_m=0.3"])
    from labd.assembly import build_pipeline

    with pytest.raises(TrajectoryError, match=r"beyond the beam's half length 0\.5 m"):
        build_pipeline(cfg)


def test_the_can_daq_refuses_rigs_it_does_not_carry() -> None:
    from hw.can.backend import check_rig_fits

    with pytest.raises(
        ConfigError, match=r"backend 'can': rig ball-beam has sensors \['encoder', 'analog'\]"
    ):
        check_rig_fits("ball-beam")
    check_rig_fits("lab-cart")
