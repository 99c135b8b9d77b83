"""The generic DLA law on the thesis's classes of specified coordinates (Chapter 2).

The cart (specified = actuated, acceleration level), the ball and beam (specified = unactuated), the
rolling wheel with every axis specified ("none") and with θ from the φ row of (2.2) ("velocity").
The strongest check is Lyapunov's: with the plant equal to the model, (2.1) under the law's command
must give V̇ = −sᵀK_v s + sᵀP[u₁; u₂] exactly ((2.9), (2.29)): that holds only if (2.19), (2.20), the
second matching equation, the G cancellation and the lower rows of (2.2) are all satisfied.
"""

from __future__ import annotations

import numpy as np
import pytest

from controllers.dla import DlaLaw
from labd.config import load_config
from labd.core.errors import ConfigError, ControllerFault
from rigs.ball_beam import BallBeamRig
from rigs.cart.dla import cart_law_from_config
from rigs.cart.model import CartPendulumModel, CartPendulumParams
from rigs.rolling_wheel import FigureEightPath, RollingWheelPlant, RollingWheelRig

LAB = load_config()
PARAMS = CartPendulumParams.from_config(LAB.rig.plant)
WHEEL_KDF = [[20.0, -1.0, -3.0], [-1.0, 20.0, 1.0], [-3.0, 1.0, 2.0]]  # Table 4.1
BB_KDF = [[5.0, -25.0], [-25.0, 606.0]]  # Table 3.3, order (θ, r)
PATH = FigureEightPath(duration_s=14.0)


def ball_beam_law(**kw: object) -> DlaLaw:
    """Table 3.3's law on the ball and beam (γ = 0, the printed "ν")."""
    args: dict = {"kdf": BB_KDF, "lam": [0.05, 2.0], "gamma": 0.0, "alpha1": 1.0, "beta": -1000.0}
    return DlaLaw(BallBeamRig(), **(args | {"bound_theta": 0.991} | kw))


def wheel_law(scheme: str, **kw: object) -> DlaLaw:
    """Table 4.1's law on the wheel (γ = 0.75, the printed "ν")."""
    rig = RollingWheelRig(RollingWheelPlant(theta_desired="law" if scheme == "law" else "inverse-dynamics"))
    args: dict = {"kdf": WHEEL_KDF, "lam": [1.0, 1.0, 10.0], "gamma": 0.75, "alpha1": 1.0, "beta": -100.0}
    return DlaLaw(rig, **(args | kw))


def _sym_system(law: DlaLaw, p: np.ndarray) -> np.ndarray:
    """(2.19) as a matrix on the unknowns, built independently: column k = upper triangle of sym(P X_k)."""
    n, m = law.n, law.m
    cols = []
    for a in range(m):
        for j in range(n):
            x = np.zeros((n, n))
            x[a, j] = 1.0
            cols.append(p @ x + x.T @ p.T)
    for i in range(m, n):
        for j in range(i, n):
            x = np.zeros((n, n))
            x[i, j] = x[j, i] = -1.0
            cols.append(p @ x + x.T @ p.T)
    iu = np.triu_indices(n)
    return np.stack([c[iu] for c in cols], axis=1)


def _case(law: DlaLaw, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """A random plant state and desired point near the operating region of each rig."""
    n = law.n
    if n == 3:  # the wheel, along its path
        t = float(rng.uniform(0.5, 13.0))
        q_d, dq_d, ddq_d = PATH.sample(t)
        q = q_d + rng.normal(0, 0.02, 3)
        dq = dq_d + rng.normal(0, 0.1, 3)
        return q, dq, q_d, dq_d, ddq_d
    if isinstance(law.rig, BallBeamRig):  # also the velocity-level variant
        q_d = np.array([rng.uniform(-0.01, 0.01), rng.uniform(0.1, 0.3)])
        dq_d, ddq_d = rng.normal(0, 0.03, 2), rng.normal(0, 0.01, 2)
        return q_d + rng.normal(0, [0.002, 0.003]), dq_d + rng.normal(0, 0.01, 2), q_d, dq_d, ddq_d
    q_d = np.array([rng.uniform(0.0, 0.4), rng.uniform(-0.05, 0.05)])
    dq_d, ddq_d = rng.normal(0, 0.05, 2), rng.normal(0, 0.01, 2)
    return q_d + rng.normal(0, 0.02, 2), dq_d + rng.normal(0, 0.1, 2), q_d, dq_d, ddq_d


class BallBeamVelocityRig(BallBeamRig):
    """The ball and beam with θ_d at velocity level: exercises M[L, U] ≠ 0 in the backward difference."""

    desired_mode = "velocity"


LAWS = {
    "cart (specified actuated)": lambda: cart_law_from_config(PARAMS, LAB.controller.dla),
    "ball-beam (specified unactuated)": ball_beam_law,
    "ball-beam, θ_d at velocity level": lambda: DlaLaw(
        BallBeamVelocityRig(), kdf=BB_KDF, lam=[0.05, 2.0], gamma=0.5, alpha1=1.0, beta=-1000.0
    ),
    "wheel scheme 1 (all specified)": lambda: wheel_law("inverse-dynamics"),
    "wheel scheme 2 (θ at velocity level)": lambda: wheel_law("law"),
    "wheel scheme 2, RK4": lambda: wheel_law("law", integrator="rk4"),
}


@pytest.mark.parametrize("which", list(LAWS))
def test_lyapunov_derivative_is_exactly_the_perturbation_term(which: str) -> None:
    """(2.9)/(2.29): the closed loop of model and law gives V̇ = −sᵀK_v s + sᵀP u, whatever the state."""
    rng = np.random.default_rng(42)
    period = 1e-3
    worst = 0.0
    for _ in range(40):
        law = LAWS[which]()
        rig = law.rig
        q, dq, q_d, dq_d, ddq_d = _case(law, rng)
        spec = law.spec
        law.kd = law.kdf * (1.0 + 0.02 * rng.uniform(-1, 1, law.kdf.shape))
        law.kd = 0.5 * (law.kd + law.kd.T)
        law.q_d_u = q_d[law.unspec] + rng.normal(0, 0.005, len(law.unspec))
        law.dq_d_u = dq_d[law.unspec] + rng.normal(0, 0.01, len(law.unspec))
        kd = law.kd.copy()
        out = law.step(q, dq, q_d[spec], dq_d[spec], ddq_d[spec], period)
        force = rig.input_matrix() @ out.command
        mm = rig.mass_matrix(q)
        ddq = np.linalg.solve(
            mm, force - (rig.coriolis_matrix(q, dq) + rig.damping_matrix()) @ dq - rig.gravity_vector(q)
        )
        lam = law.lam_v
        ddq_r = out.ddq_d - lam * (dq - out.dq_d)
        s = (dq - out.dq_d) + lam * (q - out.q_d)
        np.testing.assert_allclose(s, out.s, rtol=1e-12, atol=1e-14)
        sdot = ddq - ddq_r
        vdot = float(s @ kd @ sdot + 0.5 * s @ out.kd_dot @ s)
        p = kd @ np.linalg.inv(mm / law.b)
        expected = float(-s @ out.kv @ s + s @ p @ np.concatenate([out.u1, out.u2]))
        scale = float(
            abs(s @ kd @ sdot) + abs(s @ out.kv @ s) + abs(s @ p @ np.concatenate([out.u1, out.u2]))
        )
        worst = max(worst, abs(vdot - expected) / scale)
    assert worst < 1e-9, worst


@pytest.mark.parametrize("which", list(LAWS))
def test_lower_rows_of_the_control_law_vanish(which: str) -> None:
    """The lower n − m rows of (2.2) are zero with the law's desired history (or its u₂, all specified)."""
    rng = np.random.default_rng(5)
    law = LAWS[which]()
    rig = law.rig
    for _ in range(20):
        q, dq, q_d, dq_d, ddq_d = _case(law, rng)
        prev = law.dq_d_u.copy()
        out = law.step(q, dq, q_d[law.spec], dq_d[law.spec], ddq_d[law.spec], 2e-3)
        b = law.b
        lam = law.lam_v
        dq_r = out.dq_d - lam * (q - out.q_d)
        ddq_r = out.ddq_d - lam * (dq - out.dq_d)
        mm = rig.mass_matrix(q)
        rows = mm @ ddq_r + (rig.coriolis_matrix(q, dq) + rig.damping_matrix()) @ dq_r
        rows += rig.gravity_vector(q) - law.gamma * mm @ out.s
        lower = rows[law.m :] / b + out.u2
        assert np.max(np.abs(lower)) < 1e-10 * max(1.0, float(np.max(np.abs(rows)))), lower
        if law.mode == "velocity":  # the backward difference, on the unspecified axis
            np.testing.assert_allclose(
                out.ddq_d[law.unspec], (out.dq_d[law.unspec] - prev) / 2e-3, rtol=1e-12
            )
        # the specified axes keep exactly what the trajectory asked
        np.testing.assert_array_equal(out.q_d[law.spec], q_d[law.spec])
        np.testing.assert_array_equal(out.ddq_d[law.spec], ddq_d[law.spec])


def test_first_matching_equation_minimum_norm_for_the_wheel_and_exact_for_the_cart() -> None:
    """m = 2: 7 unknowns for 6 equations, the minimum-norm solution with a tiny residual; m = 1: exact."""
    rng = np.random.default_rng(8)
    law = wheel_law("inverse-dynamics")
    for _ in range(30):
        q, dq, q_d, dq_d, ddq_d = _case(law, rng)
        kd = np.array(WHEEL_KDF) + np.diag(rng.uniform(0, 5, 3))
        law.kd = kd.copy()
        out = law.step(q, dq, q_d, dq_d, ddq_d, 2e-3)
        p = kd @ np.linalg.inv(law.rig.mass_matrix(q))
        a = _sym_system(law, p)
        rhs = (-law.beta * (kd - law.kdf))[np.triu_indices(3)]
        z = np.concatenate([out.f1m.ravel(), [out.cbar[2, 2]]])
        assert a.shape == (6, 7)
        assert out.residual < 1e-9 * np.abs(rhs).max()
        np.testing.assert_allclose(a @ z, rhs, atol=1e-9 * np.abs(rhs).max())
        np.testing.assert_allclose(z, np.linalg.pinv(a) @ rhs, rtol=1e-8, atol=1e-10 * np.abs(z).max())
        # any other solution (minimum norm plus a null-space vector) is longer
        null = np.linalg.svd(a)[2][-1]
        assert np.linalg.norm(z + 0.01 * np.linalg.norm(z) * null) > np.linalg.norm(z)
        assert np.all(out.cbar[:2, :] == 0) and np.all(out.cbar[:, :2] == 0)
    cart = cart_law_from_config(PARAMS, LAB.controller.dla)
    for _ in range(30):
        q, dq, q_d, dq_d, ddq_d = _case(cart, rng)
        kd = np.array(LAB.controller.dla.kdf) * (1 + 0.03 * rng.uniform(-1, 1))
        cart.kd = kd.copy()
        out = cart.step(q, dq, q_d[:1], dq_d[:1], ddq_d[:1], 1 / 400)
        p = kd @ np.linalg.inv(CartPendulumModel(PARAMS).mass_matrix(q) / cart.b)
        a = _sym_system(cart, p)
        rhs = (-cart.beta * (kd - cart.kdf))[np.triu_indices(2)]
        z = np.linalg.solve(a, rhs)
        got = np.array([out.f1m[0, 0], out.f1m[0, 1], out.cbar[1, 1]])
        np.testing.assert_allclose(got, z, rtol=1e-12, atol=1e-12 * np.abs(z).max())
        assert out.residual <= 1e-12 * max(1.0, np.abs(rhs).max())


def test_ball_beam_law_generates_the_beam_angle_from_the_r_row() -> None:
    """Specified = unactuated: θ̈_d from the r row of (2.2) over M[r, θ] = −7/5 m R_o, integrated."""
    law = ball_beam_law(initial_q_d=[0.01], initial_dq_d=[0.02])
    q, dq = np.array([0.003, 0.12]), np.array([0.01, 0.02])
    out = law.step(q, dq, [0.11], [0.01], [0.004], 1e-3)
    assert out.q_d[0] == 0.01 and out.dq_d[0] == 0.02  # the configured initial desired state
    # (3.5) cancels all of the r row but M[r,θ] q̈_r,θ + m r θ̇ λ₁ e_θ: so θ̈_d in closed form
    m, ro, l1 = 1.5, 0.02, 0.05
    e_th, de_th = q[0] - 0.01, dq[0] - 0.02
    expected = l1 * de_th + m * q[1] * dq[0] * l1 * e_th / (1.4 * m * ro)
    assert out.ddq_d[0] == pytest.approx(expected, rel=1e-10)
    assert law.q_d_u[0] == pytest.approx(0.01 + 1e-3 * 0.02) and law.dq_d_u[0] == pytest.approx(
        0.02 + 1e-3 * expected
    )
    law.reset()
    assert law.q_d_u[0] == 0.01 and law.dq_d_u[0] == 0.02


def test_band_guard_keeps_k_d_positive_definite_inside_the_eigenvalue_band() -> None:
    law = wheel_law("inverse-dynamics", kd_band_ratio=4.0)
    lo, hi = np.linalg.eigvalsh(law.kdf)[[0, -1]]
    assert law.kd_band == pytest.approx((lo / 4.0, hi * 4.0))
    rng = np.random.default_rng(1)
    moved = 0
    for _ in range(500):
        dev = rng.normal(0, 15, (3, 3))
        dev = 0.5 * (dev + dev.T)
        k = law._bound(law.kdf + dev)
        eig = np.linalg.eigvalsh(k)
        assert eig[0] >= lo / 4.0 - 1e-9 and eig[-1] <= hi * 4.0 + 1e-9 and eig[0] > 0
        sigma = np.linalg.norm(k - law.kdf) / np.linalg.norm(dev)
        np.testing.assert_allclose(k - law.kdf, sigma * dev, atol=1e-9)  # radial: direction kept
        moved += sigma < 1.0
    assert 50 < moved < 500  # some are inside the band and left alone, many are scaled back
    # kd33 2 → 12 (the wheel's path) is inside the band: left exactly as is
    k = np.array(WHEEL_KDF)
    k[2, 2] = 12.3
    np.testing.assert_array_equal(law._bound(k), k)
    thesis = wheel_law("inverse-dynamics", variant="thesis")
    np.testing.assert_array_equal(thesis._bound(k), k)
    with pytest.raises(ControllerFault, match="band"):
        thesis._bound(np.array(WHEEL_KDF) - 1.9 * np.eye(3))


def test_cart_keeps_its_radial_box_through_either_constructor() -> None:
    """The cart's robust guard is radial_kd_scale's box, also for a rig-style law that asks for it."""
    cart = cart_law_from_config(PARAMS, LAB.controller.dla)
    assert cart.kd_guard == "box"
    dev = np.array([[30.0, -4.0], [-4.0, 2.0]])
    k = cart._bound(cart.kdf + dev)
    assert np.all(np.abs(k - cart.kdf) <= 0.1 * np.abs(cart.kdf) + 1e-12)
    assert wheel_law("inverse-dynamics").kd_guard == "band"


def test_velocity_mode_faults_where_the_phi_row_loses_theta() -> None:
    """Scheme 2 divides by C[φ, θ] = ½mR² cos θ (ψ̇ + 5 sin θ φ̇): a wheel at rest cannot set θ̇_d."""
    law = wheel_law("law")
    with pytest.raises(ControllerFault, match="q̇_d"):
        law.step(np.zeros(3), np.zeros(3), [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], 2e-3)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: wheel_law("inverse-dynamics", initial_q_d=[0.0]), "initial_q_d"),
        (lambda: ball_beam_law(initial_dq_d=[0.0, 1.0]), "initial_dq_d"),
        (lambda: wheel_law("inverse-dynamics", kd_band_ratio=1.0), "kd_band_ratio"),
        (lambda: ball_beam_law(kdf=[[5.0, -60.0], [-60.0, 606.0]]), "positive definite"),
    ],
)
def test_bad_law_settings_are_refused_in_one_line(make: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        make()  # type: ignore[operator]
    assert "\n" not in str(err.value)


def test_step_refuses_desired_values_of_the_wrong_size() -> None:
    law = wheel_law("law")
    with pytest.raises(ConfigError, match="specified axes"):
        law.step(np.zeros(3), np.array([14.0, 0.0, 0.0]), [0.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, 2e-3)


def test_velocity_mode_integrates_theta_d_once_and_keeps_theta_dot_d_for_the_difference() -> None:
    """Scheme 2: q_d,θ ← q_d,θ + T q̇_d,θ (Euler; RK4 agrees to O(T²)), q̇_d,θ is algebraic each tick."""
    q_d, dq_d, ddq_d = PATH.sample(2.0)
    q, dq = q_d + np.array([0.01, 0.02, -0.01]), dq_d + np.array([0.05, -0.02, 0.01])
    spec = [0, 2]
    steps = {}
    for integ in ("euler", "rk4"):
        law = wheel_law("law", integrator=integ, initial_q_d=[q_d[1]], initial_dq_d=[dq_d[1]])
        out = law.step(q, dq, q_d[spec], dq_d[spec], ddq_d[spec], 2e-3)
        assert law.dq_d_u[0] == out.dq_d[1]  # this tick's θ̇_d, for the next backward difference
        steps[integ] = law.q_d_u[0]
        if integ == "euler":
            assert law.q_d_u[0] == pytest.approx(q_d[1] + 2e-3 * out.dq_d[1], rel=1e-14)
    assert steps["rk4"] == pytest.approx(steps["euler"], abs=10 * 2e-3**2)
    assert steps["rk4"] != steps["euler"]
