"""The ball and beam of Chapter 3: the model (3.3) against physics, and the DLA law against Table 3.4.

Closed loop: the true plant (3.3) by RK4 under a zero-order-held torque, the law at 1 kHz on exact
states (tests/rig_closed_loop.py), Table 3.3's constants, r(0) = 0.1 m, everything else 0.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from rig_closed_loop import ClosedLoop, run
from scipy.integrate import solve_ivp

from controllers.dla import DlaLaw
from labd.core.errors import TrajectoryError
from labd.rigview import describe_rig
from rigs.ball_beam import (
    BallBeamPlant,
    BallBeamRig,
    BallBeamSensors,
    BallCosineTrajectory,
    thesis_law,
    validate_ball_trajectory,
)
from rigs.base import check_rig

PLANT = BallBeamPlant()
KDF = [[5.0, -25.0], [-25.0, 606.0]]  # Table 3.3, order (θ, r)


def _law(plant: BallBeamPlant = PLANT) -> DlaLaw:
    """Table 3.3: Λ = diag(0.05, 2), γ = 0 (the printed "ν"), α = 1, β = −1000; θ = 0.9910 (Table 3.4)."""
    law = thesis_law(plant)
    np.testing.assert_array_equal(law.kdf, KDF)
    assert (law.gamma, law.alpha1, law.beta, law.bound_theta) == (0.0, 1.0, -1000.0, 0.9910)
    return law


def _closed_loop(law: DlaLaw, duration_s: float, rate_hz: float) -> tuple[ClosedLoop, dict[str, np.ndarray]]:
    traj = BallCosineTrajectory(0.1, 0.3)
    names = ("r_d", "theta_d", "delta", "c1", "c2", "c3", "bound", "kd_min_eig")
    logged: dict[str, list[float]] = {k: [] for k in names}

    def control(t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        r_d = traj.sample(t)
        st = law.step(q, dq, [r_d[0]], [r_d[1]], [r_d[2]], 1.0 / rate_hz)
        for k, v in zip(
            names, (r_d[0], st.q_d[0], st.delta, st.c1, st.c2, st.c3, st.bound, st.c1), strict=True
        ):
            logged[k].append(v)
        return st.command

    res = run(BallBeamRig(PLANT), control, np.array([0.0, 0.1]), np.zeros(2), duration_s, rate_hz)
    return res, {k: np.array(v) for k, v in logged.items()}


def test_rig_description_is_consistent() -> None:
    rig = BallBeamRig()
    check_rig(rig)
    d = describe_rig(rig)
    assert [a["name"] for a in d["axes"]] == ["theta", "r"] and d["specified"] == ["r"]
    assert [a["actuated"] for a in d["axes"]] == [True, False]
    assert rig.inputs[0].name == "torque_nm" and rig.input_gain == 1.0
    assert [(s.name, s.kind) for s in rig.sensors] == [("beam", "encoder"), ("ball", "analog")]
    assert rig.specified_indices == (1,) and rig.unspecified_indices == (0,)
    assert rig.limits().inputs["torque_nm"] == PLANT.max_torque_nm
    assert {p.name for p in rig.parameters()} >= {"Ī", "m", "R_o", "C_d", "g"}


def _ball_kinetic_energy(q: np.ndarray, dq: np.ndarray, p: BallBeamPlant) -> float:
    """Beam plus a solid sphere rolling on it, from the kinematics (not from M)."""
    th, r = q
    dth, dr = dq
    ro, m = p.ball_radius_m, p.ball_mass_kg
    # the ball's centre sits R_o above the beam's axis: (r cos θ − R_o sin θ, r sin θ + R_o cos θ)
    vx = dr * math.cos(th) - r * math.sin(th) * dth - ro * math.cos(th) * dth
    vy = dr * math.sin(th) + r * math.cos(th) * dth - ro * math.sin(th) * dth
    spin = dth - dr / ro  # rolling without slip on the beam
    return (
        0.5 * p.beam_inertia_kgm2 * dth**2 + 0.5 * m * (vx * vx + vy * vy) + 0.5 * 0.4 * m * ro * ro * spin**2
    )


def test_mass_matrix_is_the_rolling_sphere_kinetic_energy_and_g_its_potential() -> None:
    rig = BallBeamRig()
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform([-0.3, -0.4], [0.3, 0.4])
        mass = np.zeros((2, 2))
        for i in range(2):
            for j in range(2):
                e_i, e_j = np.eye(2)[i], np.eye(2)[j]
                # T is quadratic in q̇: its Hessian is M exactly, by a polarisation identity
                mass[i, j] = _ball_kinetic_energy(q, e_i + e_j, PLANT) - _ball_kinetic_energy(
                    q, e_i - e_j, PLANT
                )
        np.testing.assert_allclose(mass / 2.0, rig.mass_matrix(q), rtol=1e-12, atol=1e-15)
        h = 1e-6
        grad = [
            (
                rig.energy_j(q + h * np.eye(2)[k], np.zeros(2))
                - rig.energy_j(q - h * np.eye(2)[k], np.zeros(2))
            )
            / (2 * h)
            for k in range(2)
        ]
        np.testing.assert_allclose(grad, rig.gravity_vector(q), rtol=1e-7, atol=1e-9)


def test_coriolis_matrix_matches_christoffel_symbols_of_m() -> None:
    rig = BallBeamRig()
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(20):
        q, dq = rng.uniform(-0.4, 0.4, 2), rng.uniform(-2, 2, 2)
        dm = [
            (rig.mass_matrix(q + h * np.eye(2)[k]) - rig.mass_matrix(q - h * np.eye(2)[k])) / (2 * h)
            for k in range(2)
        ]
        # (C q̇)_i = Σ_jk ½(∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i) q̇_j q̇_k
        cq = np.array(
            [
                sum(
                    0.5 * (dm[k][i, j] + dm[j][i, k] - dm[i][j, k]) * dq[j] * dq[k]
                    for j in range(2)
                    for k in range(2)
                )
                for i in range(2)
            ]
        )
        np.testing.assert_allclose(rig.coriolis_matrix(q, dq) @ dq, cq, rtol=1e-7, atol=1e-9)
        mdot = dm[0] * dq[0] + dm[1] * dq[1]
        skew = mdot - 2.0 * rig.coriolis_matrix(q, dq)
        np.testing.assert_allclose(skew, -skew.T, atol=1e-7)  # Christoffel C: Ṁ − 2C is skew


def test_free_motion_without_damping_conserves_energy() -> None:
    rig = BallBeamRig(BallBeamPlant(rolling_damping_ns_per_m=0.0))
    x0 = np.array([0.1, 0.2, 0.5, -0.3])
    sol = solve_ivp(
        lambda t, x: rig.dynamics(t, x, np.zeros(1)), (0, 3.0), x0, rtol=1e-11, atol=1e-12, dense_output=True
    )
    energies = [rig.energy_j(x[:2], x[2:]) for x in sol.sol(np.linspace(0, 3.0, 200)).T]
    assert abs(sol.y[1]).max() > 0.3  # it really moved (the ball rolls)
    assert np.ptp(energies) < 1e-8 * abs(energies[0])
    # with the printed C_d = 0.16 N s/m the energy only decreases
    damped = BallBeamRig()
    sol = solve_ivp(
        lambda t, x: damped.dynamics(t, x, np.zeros(1)),
        (0, 3.0),
        x0,
        rtol=1e-11,
        atol=1e-12,
        dense_output=True,
    )
    e = [damped.energy_j(x[:2], x[2:]) for x in sol.sol(np.linspace(0, 3.0, 200)).T]
    assert np.all(np.diff(e) < 1e-12)


@pytest.mark.long
@pytest.mark.slow
def test_dla_reproduces_table_3_4_and_tracks_the_ball() -> None:
    """60 s at 1 kHz: δ, c1, c2 = c4, c3 of Table 3.4; ball RMS < 0.1 mm; beam within a few mrad of θ_d."""
    res, log = _closed_loop(_law(), 60.0, 1000.0)
    peak = int(np.argmax(log["delta"]))
    assert 0.005 < res.t_s[peak] < 0.03  # just after the start (≈ 0.013 s)
    assert log["delta"][peak] == pytest.approx(0.3917, rel=5e-3)
    assert log["c1"][0] == pytest.approx(3.9618, rel=5e-3)
    assert log["c2"][peak] == pytest.approx(607.0432, rel=1e-3)
    assert log["c3"].min() == pytest.approx(4.1617, rel=1e-2)
    # B as (2.53) gives it from the same tick (Table 3.4's 726.8972 does not follow from its own rows)
    c1, c2, c3, d = (log[k][peak] for k in ("c1", "c2", "c3", "delta"))
    assert log["bound"][peak] == pytest.approx(c2 / c3 * math.sqrt(c2 / c1) * d / 0.9910, rel=1e-12)
    err = res.q[:, 1] - log["r_d"]
    assert np.sqrt(np.mean(err**2)) < 1e-4
    assert np.max(np.abs(res.q[:, 0] - log["theta_d"])) < 5e-3
    assert np.all(log["kd_min_eig"] > 0)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("mass_factor", "inertia_factor", "rms_limit_m"),
    [(1.2, 1.0, 0.015), (0.8, 1.0, 0.015), (1.0, 1.2, 2e-4), (1.0, 0.8, 2e-4)],
)
def test_ball_still_tracks_with_20_percent_model_errors(
    mass_factor: float, inertia_factor: float, rms_limit_m: float
) -> None:
    """±20 % ball mass or beam inertia in the controller's model only (the plant keeps Table 3.3).

    One period of (3.4) (21 s) at 1 kHz. A wrong ball mass mis-cancels the ball's weight on the beam
    (G_θ = m g r cos θ) and λ₁ = 0.05 leaves the beam angle almost without feedback: ≈ 11 mm RMS on
    the 0.2 m stroke, no drift. A wrong beam inertia hardly shows (≈ 0.05 mm).
    """
    model = BallBeamPlant(
        ball_mass_kg=PLANT.ball_mass_kg * mass_factor,
        beam_inertia_kgm2=PLANT.beam_inertia_kgm2 * inertia_factor,
    )
    res, log = _closed_loop(_law(model), 21.0, 1000.0)
    err = res.q[:, 1] - log["r_d"]
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms < rms_limit_m, rms
    assert np.max(np.abs(err)) < 2.0 * rms_limit_m
    assert np.max(np.abs(res.q[:, 0])) < 0.01  # the beam stays within 10 mrad of level


def test_trajectory_3_4_and_its_peaks() -> None:
    traj = BallCosineTrajectory(0.1, 0.3)
    assert traj.sample(0.0) == pytest.approx((0.1, 0.0, 0.1 * 0.09))
    t = np.linspace(0, 30, 3001)
    r = np.array([traj.sample(float(x)) for x in t])
    np.testing.assert_allclose(np.gradient(r[:, 0], t), r[:, 1], atol=1e-4)
    np.testing.assert_allclose(np.gradient(r[:, 1], t), r[:, 2], atol=1e-4)
    pk = traj.peaks()
    assert pk.position_m == pytest.approx(np.abs(r[:, 0]).max(), rel=1e-6)
    assert pk.velocity_mps == pytest.approx(np.abs(r[:, 1]).max(), rel=1e-6)
    assert validate_ball_trajectory(traj, PLANT) == pk


def test_a_path_off_the_beam_or_beyond_the_motor_is_refused() -> None:
    with pytest.raises(
        TrajectoryError, match=r"\|r_d\| = 0\.9 m, beyond the beam's half length 0\.5 m"
    ) as err:
        validate_ball_trajectory(BallCosineTrajectory(0.3, 0.3), PLANT)
    assert "\n" not in str(err.value)
    weak = BallBeamPlant(max_torque_nm=2.0)  # m g r_max = 1.5·9.81·0.3 = 4.4 N·m
    with pytest.raises(TrajectoryError, match=r"4\.415 N·m .* motor limit 2 N·m"):
        validate_ball_trajectory(BallCosineTrajectory(0.1, 0.3), weak)


def test_sensor_counts_to_positions() -> None:
    s = BallBeamSensors()
    np.testing.assert_allclose(s.positions(1024, 2048 + 410), [math.pi / 2, 410 / 4096])


def test_a_path_that_needs_the_beam_tilted_beyond_its_limit_is_refused() -> None:
    """The closed form of the tilt (3.4) needs is the r row of (3.3) sampled along the path."""
    traj = BallCosineTrajectory(0.1, 4.0)
    t = np.linspace(0.0, 2.0 * math.pi / 4.0, 20001)
    samples = np.array([traj.sample(float(x)) for x in t])
    need = np.abs(1.4 * samples[:, 2] + PLANT.rolling_damping_ns_per_m / PLANT.ball_mass_kg * samples[:, 1])
    sin_theta = float(need.max()) / PLANT.gravity_mps2  # 0.228: inside the 0.35 rad limit
    validate_ball_trajectory(traj, PLANT)
    tight = BallBeamPlant(max_beam_angle_rad=0.95 * math.asin(sin_theta))
    with pytest.raises(TrajectoryError, match=r"rad to move the ball, beyond max_beam_angle_rad") as err:
        validate_ball_trajectory(traj, tight)
    assert float(err.value.args[0].split("tilted ")[1].split(" rad")[0]) == pytest.approx(
        math.asin(sin_theta), rel=1e-4
    )


def test_the_cli_refuses_a_ball_path_beyond_the_motor_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from labd.cli import main
    from labd.config import config_dir

    out = tmp_path / "x.mcap"
    argv = ["run", "trajectory", "--config", str(config_dir() / "ball-beam.toml"), "--fast"]
    rc = main([*argv, "--set", "rig.plant.max_torque_nm=2.0", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "needs at least 4.415 N·m to hold the ball at 0.3 m, above the motor limit 2 N·m" in err
    assert not out.exists()  # refused before anything ran
