"""The rolling wheel of Chapter 4: (4.1) against a disc's Lagrange–d'Alembert equations, the path
(4.4)–(4.7), and feed-forward against both DLA schemes with and without the 1 N·m disturbance.

Closed loop: the true plant (4.1) plus the contact point (4.2)–(4.3) by RK4 under zero-order-held
torques, the law at 500 Hz on exact states, Table 4.1's constants, 14 s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from rig_closed_loop import run
from scipy.integrate import solve_ivp

from labd.core.errors import TrajectoryError
from rigs.base import check_rig
from rigs.rolling_wheel import (
    FigureEightPath,
    RollingWheelPlant,
    RollingWheelRig,
    RollingWheelSensors,
    RollingWheelThetaLawRig,
    WheelFeedForward,
    contact_velocity,
    integrate_contact_xy,
    thesis_law,
)

PLANT = RollingWheelPlant()
M, R, G = PLANT.wheel_mass_kg, PLANT.wheel_radius_m, PLANT.gravity_mps2
KDF = [[20.0, -1.0, -3.0], [-1.0, 20.0, 1.0], [-3.0, 1.0, 2.0]]  # Table 4.1
PATH = FigureEightPath(duration_s=15.0)
RATE_HZ = 500.0


# --- an independent derivation: the disc's Lagrangian in (x, y, ψ, θ, φ) with the no-slip constraint -----
def _lagrangian(big_q: np.ndarray, big_dq: np.ndarray) -> float:
    """Uniform disc (½mR² about its axle, ¼mR² about a diameter); contact point (x, y), heading φ,
    tilt θ about the travel direction, rolling ψ about the axle."""
    th, phi = big_q[3], big_q[4]  # L does not depend on x, y, ψ
    dx, dy, dpsi, dth, dphi = big_dq
    t = np.array([math.cos(phi), math.sin(phi), 0.0])  # travel direction
    nrm = np.array([-math.sin(phi), math.cos(phi), 0.0])  # horizontal, across
    z = np.array([0.0, 0.0, 1.0])
    u = math.cos(th) * z - math.sin(th) * nrm  # contact → centre, unit
    axle = np.cross(u, t)  # = cos θ n + sin θ z
    du = dth * (-math.sin(th) * z - math.cos(th) * nrm) + dphi * math.sin(th) * t
    v_centre = np.array([dx, dy, 0.0]) + R * du
    omega = dphi * z + dth * t + dpsi * axle
    w_axle = float(omega @ axle)
    rot = 0.5 * (0.5 * M * R * R) * w_axle**2 + 0.5 * (0.25 * M * R * R) * (float(omega @ omega) - w_axle**2)
    return 0.5 * M * float(v_centre @ v_centre) + rot - M * G * R * math.cos(th)


def _reduced_equations(q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
    """Jᵀ(d/dt ∂L/∂Q̇ − ∂L/∂Q) along ẋ = R cos φ ψ̇, ẏ = R sin φ ψ̇, by central differences."""
    psi, th, phi = q
    big_q = np.array([0.0, 0.0, psi, th, phi])
    jac = np.array([[R * math.cos(phi), 0, 0], [R * math.sin(phi), 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    big_dq = jac @ dq
    djac_dq = np.array([-R * math.sin(phi) * dq[2] * dq[0], R * math.cos(phi) * dq[2] * dq[0], 0, 0, 0])
    big_ddq = jac @ ddq + djac_dq
    h = 1e-4  # nested central differences: truncation ~h², rounding ~ε/h²
    eye = np.eye(5)

    def dl_ddq(qq: np.ndarray, vv: np.ndarray) -> np.ndarray:  # ∂L/∂Q̇
        return np.array(
            [
                (_lagrangian(qq, vv + h * eye[i]) - _lagrangian(qq, vv - h * eye[i])) / (2 * h)
                for i in range(5)
            ]
        )

    hess_v = np.array(
        [
            (dl_ddq(big_q, big_dq + h * eye[j]) - dl_ddq(big_q, big_dq - h * eye[j])) / (2 * h)
            for j in range(5)
        ]
    ).T
    hess_q = np.array(
        [
            (dl_ddq(big_q + h * eye[j], big_dq) - dl_ddq(big_q - h * eye[j], big_dq)) / (2 * h)
            for j in range(5)
        ]
    ).T
    dl_dq = np.array(
        [
            (_lagrangian(big_q + h * eye[i], big_dq) - _lagrangian(big_q - h * eye[i], big_dq)) / (2 * h)
            for i in range(5)
        ]
    )
    euler = hess_v @ big_ddq + hess_q @ big_dq - dl_dq
    return jac.T @ euler


def test_model_4_1_is_the_rolling_disc() -> None:
    """M q̈ + C q̇ + G of (4.1) equals the reduced Lagrange–d'Alembert equations of a rolling disc."""
    rig = RollingWheelRig()
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform([-3, -0.6, -3], [3, 0.6, 3])
        dq = rng.uniform(-3, 3, 3)
        ddq = rng.uniform(-2, 2, 3)
        ours = rig.mass_matrix(q) @ ddq + rig.coriolis_matrix(q, dq) @ dq + rig.gravity_vector(q)
        np.testing.assert_allclose(ours, _reduced_equations(q, dq, ddq), rtol=1e-5, atol=1e-5)
        # the velocity terms alone (q̈ = 0): C q̇ + G, so C is checked apart from M
        np.testing.assert_allclose(
            rig.coriolis_matrix(q, dq) @ dq + rig.gravity_vector(q),
            _reduced_equations(q, dq, np.zeros(3)),
            atol=1e-5,
        )


def test_free_wheel_conserves_energy_and_c_is_not_christoffel() -> None:
    rig = RollingWheelRig()
    x0 = np.array([0.0, 0.15, 0.3, 8.0, 0.2, 0.5])  # rolling at 4 m/s, tilted and tilting

    def rates(t: float, x: np.ndarray) -> np.ndarray:
        return np.concatenate([rig.dynamics(t, x[:6], np.zeros(2)), contact_velocity(x[:3], x[3:6], R)])

    sol = solve_ivp(
        rates, (0.0, 5.0), np.concatenate([x0, [0.0, 0.0]]), rtol=1e-11, atol=1e-12, dense_output=True
    )
    xs = sol.sol(np.linspace(0, 5.0, 300)).T
    energies = [rig.energy_j(x[:3], x[3:6]) for x in xs]
    assert np.ptp(energies) < 1e-8 * abs(energies[0])
    assert np.ptp(xs[:, 2]) > 0.5 and np.hypot(xs[-1, 6], xs[-1, 7]) > 5.0  # it turned and travelled
    # the contact point from a run's samples (trapezoid) agrees with the integrated states
    t = np.linspace(0, 5.0, 300)
    xy = integrate_contact_xy(t, xs[:, :3], xs[:, 3:6], R)
    np.testing.assert_allclose(xy, xs[:, 6:8], atol=2e-3)
    # q̇ᵀ(Ṁ − 2C)q̇ = 0 (energy), yet Ṁ − 2C is not skew-symmetric
    q, dq, h = np.array([0.3, 0.4, 0.2]), np.array([5.0, 0.7, -0.6]), 1e-6
    mdot = (rig.mass_matrix(q + h * dq) - rig.mass_matrix(q - h * dq)) / (2 * h)
    n = mdot - 2.0 * rig.coriolis_matrix(q, dq)
    assert abs(dq @ n @ dq) < 1e-6
    assert np.max(np.abs(n + n.T)) > 1.0


def test_rigs_and_schemes() -> None:
    one = RollingWheelRig()
    two = RollingWheelRig(RollingWheelPlant(theta_desired="law"))
    assert type(two) is RollingWheelThetaLawRig and type(one) is RollingWheelRig
    for rig in (one, two):
        check_rig(rig)
        assert [a.name for a in rig.axes] == ["psi", "theta", "phi"] and rig.m == 2
        assert [u.name for u in rig.inputs] == ["tau_psi_nm", "tau_theta_nm"]
        assert [s.kind for s in rig.sensors] == ["encoder"] * 3
    assert one.desired_mode == "none" and one.specified_indices == (0, 1, 2)
    assert two.desired_mode == "velocity" and two.unspecified_indices == (1,)
    np.testing.assert_allclose(
        RollingWheelSensors().positions(1024, -512, 2048), [math.pi / 2, -math.pi / 4, math.pi]
    )


def test_figure_eight_path() -> None:
    """(4.4)–(4.7): Chapter 4's start values, a continuous heading; (4.2)–(4.3) reproduce x_d, y_d."""
    q_d, dq_d, _ = PATH.sample(0.0)
    assert dq_d[0] == pytest.approx(14.1421, abs=1e-4) and q_d[2] == pytest.approx(0.7854, abs=1e-4)
    assert dq_d[1] == pytest.approx(0.013258, abs=1e-6)  # θ̇_d(0) consistent with the φ row (not 0.0531)
    t = np.linspace(0.0, 14.0, 7001)
    samples = [PATH.sample(float(x)) for x in t]
    qs = np.array([s[0] for s in samples])
    dqs = np.array([s[1] for s in samples])
    assert np.max(np.abs(np.diff(qs[:, 2]))) < 0.01  # no jump at t = π s
    r, w = PATH.size_m, PATH.omega_radps
    plain = np.arctan((r * w * np.cos(2 * w * t)) / (r * w * np.cos(w * t)))  # arctan(ẏ_d/ẋ_d)
    assert np.max(np.abs(np.diff(plain))) > 3.0  # … where a plain arctan jumps by π
    h = 1e-4
    for tc in np.linspace(0.01, 13.99, 97):  # q̇_d, q̈_d are the derivatives of q_d, q̇_d
        lo, mid, hi = PATH.sample(tc - h), PATH.sample(tc), PATH.sample(tc + h)
        np.testing.assert_allclose((hi[0] - lo[0]) / (2 * h), mid[1], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose((hi[1] - lo[1]) / (2 * h), mid[2], rtol=1e-5, atol=1e-6)
    # along the path the φ row of (4.1) needs no torque, so (ψ, θ, φ)_d is a motion of the wheel
    ff = WheelFeedForward(RollingWheelRig(), PATH)
    assert max(abs(ff.inverse_dynamics(*s)[2]) for s in samples[::50]) < 1e-9
    xy = integrate_contact_xy(t, qs, dqs, R, PATH.xy(0.0))
    np.testing.assert_allclose(xy, np.array([PATH.xy(float(x)) for x in t]), atol=2e-4)
    # the per-sample table agrees with the integrator's dense output
    rng = np.random.default_rng(2)
    worst = max(
        np.abs(np.array(PATH._table(tc)) - PATH._solution.sol(tc)).max() for tc in rng.uniform(0, 15, 500)
    )
    assert worst < 1e-9
    with pytest.raises(TrajectoryError, match="outside its 0…15 s"):
        PATH.sample(20.0)


def _run(controller: str, disturbed: bool, dtheta0: float | None = None) -> dict[str, float]:
    plant = RollingWheelRig()
    log: list[np.ndarray] = []
    if controller == "feedforward":
        ff = WheelFeedForward(plant, PATH)

        def control(t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
            return ff.torques(t)

    else:
        model = RollingWheelPlant(theta_desired="law" if controller == "dla-2" else "inverse-dynamics")
        law = thesis_law(PATH, model)
        np.testing.assert_array_equal(law.kdf, KDF)
        rig = law.rig
        spec = list(rig.specified_indices)

        def control(t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
            q_d, dq_d, ddq_d = PATH.sample(t)
            st = law.step(q, dq, q_d[spec], dq_d[spec], ddq_d[spec], 1.0 / RATE_HZ)
            log.append(np.array([np.linalg.eigvalsh(st.kd)[0], st.kd[2, 2], st.residual]))
            return st.command

    def disturbance(t: float) -> np.ndarray:
        return np.array([1.0 if 1.0 <= t < 1.5 else 0.0, 0.0, 0.0])

    s0 = PATH.sample(0.0)
    dq0 = np.array([s0[1][0], s0[1][1] if dtheta0 is None else dtheta0, 0.0])
    res = run(
        plant,
        control,
        s0[0],
        dq0,
        14.0,
        RATE_HZ,
        disturbance=disturbance if disturbed else None,
        auxiliary=lambda q, dq: contact_velocity(q, dq, R),
        aux0=np.array(PATH.xy(0.0)),
    )
    err = np.linalg.norm(res.aux - np.array([PATH.xy(float(t)) for t in res.t_s]), axis=1)
    q_d_end = PATH.sample(float(res.t_s[-1]))[0]
    out = {
        "xy_max_m": float(err.max()),
        "xy_rms_m": float(np.sqrt(np.mean(err**2))),
        "xy_end_m": float(err[-1]),
        "orientation_end_rad": float(np.max(np.abs(res.q[-1] - q_d_end))),
    }
    if log:
        arr = np.array(log)
        out |= {
            "kd_min_eig": float(arr[:, 0].min()),
            "kd33_max": float(arr[:, 1].max()),
            "residual": float(arr[:, 2].max()),
        }
    return out


@pytest.mark.parametrize("size_m, omega", [(10.0, 0.5), (7.3, 0.37), (12.1, 0.913)])
def test_the_ticks_plane_rates_are_the_readable_derivatives_bit_for_bit(size_m: float, omega: float) -> None:
    """The path's per-tick rates take their constant factors from construction: the same products in
    the same order as the readable derivatives (4.7), so the same bits, at any size and rate."""
    path = FigureEightPath(size_m, omega, duration_s=1.0)
    for t in np.linspace(0.0, 40.0, 4001).tolist():
        xs, ys = path._derivs(t)
        assert path._plane_rates(t) == (*xs[1:], *ys[1:])


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["feedforward", "dla-1", "dla-2"])
def test_every_controller_tracks_the_figure_eight_without_disturbance(controller: str) -> None:
    r = _run(controller, disturbed=False)
    assert r["xy_max_m"] < 0.03, r
    assert r["orientation_end_rad"] < 0.01, r
    if controller != "feedforward":
        assert r["kd_min_eig"] > 0 and r["kd33_max"] > 10.0, r  # K_D moves far from K_Df, stays PD
        assert r["residual"] < 1e-9, r


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["feedforward", "dla-1", "dla-2"])
def test_disturbance_on_psi_throws_feedforward_off_the_path_but_not_dla(controller: str) -> None:
    """1 N·m on ψ from 1.0 to 1.5 s (Figures 4.6–4.11)."""
    r = _run(controller, disturbed=True)
    if controller == "feedforward":
        assert r["xy_end_m"] > 1.0 and r["xy_rms_m"] > 1.0, r  # metres, for good
        assert r["orientation_end_rad"] > 0.5, r
    else:
        assert r["orientation_end_rad"] < 0.01, r  # the orientation angles recover
        assert r["xy_max_m"] < 0.1, r  # (4.2)–(4.3) are open loop in x, y: a few cm stay
        assert r["kd_min_eig"] > 0, r


@pytest.mark.slow
def test_thesis_initial_tilt_rate_is_an_initial_error_the_law_removes() -> None:
    """θ̇(0) = 0.0531 rad/s as printed (the path needs 0.013258): DLA scheme 1 still converges."""
    r = _run("dla-1", disturbed=False, dtheta0=0.0531)
    assert r["orientation_end_rad"] < 0.01 and r["xy_max_m"] < 0.1, r
