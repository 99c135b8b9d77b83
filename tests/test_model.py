"""The cart-pendulum model (5.26) against physics: structure, linearisation, energy, (5.28)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from labd.config import config_dir, load_config
from rigs.cart.model import CartPendulumModel


@pytest.fixture
def lab() -> CartPendulumModel:
    return CartPendulumModel.from_config(load_config().rig.plant)


def test_mass_matrix_is_symmetric_positive_definite(lab: CartPendulumModel) -> None:
    for theta in np.linspace(-math.pi, math.pi, 37):
        m = lab.mass_matrix(np.array([0.0, theta]))
        np.testing.assert_array_equal(m, m.T)
        assert np.all(np.linalg.eigvalsh(m) > 0)
    p = lab.params
    assert p.pendulum_inertia_kgm2 == pytest.approx(p.pendulum_mass_kg * p.pendulum_length_m**2 / 3)


def test_skew_property_of_coriolis(lab: CartPendulumModel) -> None:
    """Ṁ − 2C is skew-symmetric for the physical C (a check that C matches M)."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.uniform(-1, 1, 2)
        dq = rng.uniform(-3, 3, 2)
        h = 1e-7
        mdot = (lab.mass_matrix(q + h * dq) - lab.mass_matrix(q - h * dq)) / (2 * h)
        n = mdot - 2 * lab.coriolis_matrix(q, dq)
        np.testing.assert_allclose(n + n.T, 0.0, atol=1e-6)


def test_accelerations_solve_the_matrix_form(lab: CartPendulumModel) -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        q, dq, u = rng.uniform(-1, 1, 2), rng.uniform(-2, 2, 2), rng.uniform(-10, 10)
        ddq = lab.accelerations(q, dq, lab.params.a4_n_per_v * u)
        lhs = (
            lab.mass_matrix(q) @ ddq
            + lab.coriolis_matrix(q, dq) @ dq
            + lab.damping_matrix() @ dq
            + lab.gravity_vector(q)
        )
        np.testing.assert_allclose(lhs, (lab.input_matrix() * u).ravel(), atol=1e-9)


def test_linearisation_matches_finite_differences(lab: CartPendulumModel) -> None:
    a, b = lab.linearized()
    h = 1e-6
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        col = (lab.dynamics(0, e, 0.0) - lab.dynamics(0, -e, 0.0)) / (2 * h)
        np.testing.assert_allclose(a[:, i], col, rtol=1e-6, atol=1e-9)
    col_b = (lab.dynamics(0, np.zeros(4), h) - lab.dynamics(0, np.zeros(4), -h)) / (2 * h)
    np.testing.assert_allclose(b[:, 0], col_b, rtol=1e-6)
    assert max(np.linalg.eigvals(a).real) > 0, "the upright pendulum is unstable"


def test_energy_is_conserved_without_damping() -> None:
    cfg = load_config(overrides=["rig.plant.a3_ns_per_m=0"])
    model = CartPendulumModel.from_config(cfg.rig.plant)
    x0 = np.array([0.0, 0.3, 0.1, 0.0])
    sol = solve_ivp(model.dynamics, (0, 5), x0, args=(0.0,), rtol=1e-11, atol=1e-12)
    e = [model.energy_j(sol.y[:, k]) for k in range(sol.y.shape[1])]
    assert max(abs(v - e[0]) for v in e) / abs(e[0]) < 1e-8
    assert abs(sol.y[1, -1]) > 1.0, "released from 0.3 rad the pendulum falls"


def test_on_blocks_solution_is_equation_5_28(lab: CartPendulumModel) -> None:
    sol = solve_ivp(
        lab.on_blocks_dynamics, (0, 2), [0.0, 0.0], args=(3.0,), rtol=1e-11, atol=1e-13, dense_output=True
    )
    t = np.linspace(0, 2, 50)
    np.testing.assert_allclose(sol.sol(t)[1], lab.on_blocks_step_velocity(t, 3.0), rtol=1e-7, atol=1e-10)
    p = lab.params
    steady = lab.on_blocks_step_velocity(np.array([100.0]), 3.0)[0]
    assert steady == pytest.approx(3 * p.a4_n_per_v / p.a3_ns_per_m)


def test_appendix_variant_adds_only_the_c22_entry(lab: CartPendulumModel) -> None:
    appendix = CartPendulumModel(lab.params, coriolis="appendix")
    q, dq = np.array([0.1, 0.2]), np.array([0.3, -1.5])
    diff = appendix.coriolis_matrix(q, dq) - lab.coriolis_matrix(q, dq)
    p = lab.params
    expected = np.array([[0.0, 0.0], [0.0, p.pendulum_mass_kg * p.pendulum_length_m**2 * dq[1] / 3]])
    np.testing.assert_allclose(diff, expected)


def test_chapter3_cart_is_the_ideal_force_model() -> None:
    model = CartPendulumModel.from_config(load_config(config_dir() / "chapter3-cart.toml").rig.plant)
    m = model.mass_matrix(np.zeros(2))
    np.testing.assert_allclose(m, [[5.0, -0.525], [-0.525, 0.245]])
    np.testing.assert_allclose(model.input_matrix().ravel(), [1.0, 0.0])
    np.testing.assert_allclose(model.damping_matrix(), 0.0)
