"""Trajectories: derivatives consistent with positions, peaks right, limits enforced with clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controllers.trajectory import (
    CosineTrajectory,
    MinimumJerkTrajectory,
    SmoothStepTrajectory,
    TableTrajectory,
    Trajectory,
    trajectory_from_config,
    validate_trajectory,
)
from labd.config import load_config
from labd.core.errors import TrajectoryError

LIMITS = load_config().rig.limits


def _check_derivatives(traj: Trajectory, t_end: float, exact_peaks: bool = True) -> None:
    t = np.linspace(0.0, t_end, 4001)
    x, v, a = (np.array(c) for c in zip(*(traj.sample(float(ti)) for ti in t), strict=True))
    dt = t[1] - t[0]
    np.testing.assert_allclose(
        np.gradient(x, dt)[2:-2], v[2:-2], atol=2e-3 * max(1e-9, np.abs(v).max()) + 1e-9
    )
    np.testing.assert_allclose(
        np.gradient(v, dt)[2:-2], a[2:-2], atol=2e-2 * max(1e-9, np.abs(a).max()) + 1e-9
    )
    pk = traj.peaks()
    assert np.abs(x).max() <= pk.position_m + 1e-12
    assert np.abs(v).max() == pytest.approx(pk.velocity_mps, rel=1e-3)
    if exact_peaks:
        assert np.abs(a).max() == pytest.approx(pk.acceleration_mps2, rel=2e-3)
    else:  # a table's peaks are those of its spline, including the end points the hold cuts off
        assert np.abs(a).max() <= pk.acceleration_mps2 * (1 + 1e-12)


def test_cosine_is_the_thesis_path() -> None:
    traj = CosineTrajectory(0.2, 0.25)
    assert traj.sample(0.0) == (0.0, 0.0, pytest.approx(0.2 * 0.25**2))
    x, v, _ = traj.sample(np.pi / 0.25)
    assert x == pytest.approx(0.4) and v == pytest.approx(0.0, abs=1e-15)
    _check_derivatives(traj, 30.0)


def test_smooth_step_and_minimum_jerk_move_between_the_points() -> None:
    for cls in (SmoothStepTrajectory, MinimumJerkTrajectory):
        traj = cls(0.0, 0.15, 2.0, delay_s=0.5)
        assert traj.sample(0.2) == (0.0, 0.0, 0.0)
        assert traj.sample(3.0) == (0.15, 0.0, 0.0)
        assert traj.sample(1.5)[0] == pytest.approx(0.075)
        _check_derivatives(traj, 3.0)
    mj = MinimumJerkTrajectory(0.0, 0.1, 1.0)
    assert mj.sample(0.0)[2] == 0.0 and mj.sample(1.0)[2] == 0.0  # minimum jerk: zero end accelerations


def test_csv_table_is_splined_and_held_at_its_ends(tmp_path: Path) -> None:
    path = tmp_path / "path.csv"
    t = np.linspace(0, 10, 21)
    path.write_text("t_s,x_m\n" + "".join(f"{a},{0.1 * np.sin(0.5 * a) ** 2}\n" for a in t))
    traj = TableTrajectory.from_csv(path)
    for ti in t:
        assert traj.sample(float(ti))[0] == pytest.approx(0.1 * np.sin(0.5 * ti) ** 2, abs=1e-12)
    assert traj.sample(20.0) == (pytest.approx(0.1 * np.sin(5.0) ** 2), 0.0, 0.0)
    assert traj.sample(-1.0) == (0.0, 0.0, 0.0)
    _check_derivatives(traj, 10.0, exact_peaks=False)
    cfg = load_config(overrides=["trajectory.kind=csv", f"trajectory.csv_path={path.name}"]).trajectory
    assert trajectory_from_config(cfg, base_dir=tmp_path).sample(5.0) == traj.sample(5.0)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("time,x\n0,0\n1,0.1\n", "columns t_s and x_m"),
        ("t_s,x_m\n0,0\n", "at least two rows"),
        ("t_s,x_m\n0,0\n1,abc\n", "not a number"),
        ("t_s,x_m\n0,0\n1,0.1\n1,0.2\n", "must increase"),
    ],
)
def test_bad_csv_is_refused_with_the_reason(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(TrajectoryError, match=match):
        TableTrajectory.from_csv(path)
    with pytest.raises(TrajectoryError, match="does not exist"):
        TableTrajectory.from_csv(tmp_path / "missing.csv")


def test_limits_are_enforced() -> None:
    assert validate_trajectory(CosineTrajectory(0.2, 0.25), LIMITS).position_m == pytest.approx(0.4)
    with pytest.raises(TrajectoryError, match=r"travel limit 0\.45 m"):
        validate_trajectory(CosineTrajectory(0.25, 0.25), LIMITS)
    with pytest.raises(TrajectoryError, match="velocity"):
        validate_trajectory(MinimumJerkTrajectory(0.0, 0.4, 0.5), LIMITS)
    with pytest.raises(TrajectoryError, match="acceleration"):
        validate_trajectory(SmoothStepTrajectory(0.0, 0.2, 0.5), LIMITS)
    with pytest.raises(TrajectoryError, match="csv_path"):
        trajectory_from_config(load_config(overrides=["trajectory.kind=csv"]).trajectory)
