"""The Luenberger observer: placed eigenvalues, an independent pole placement, the designed decay."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from pinned import THESIS

from controllers.observer import discretize
from labd.config import load_config
from labd.core.errors import ConfigError
from labd.simulate import simulate
from rigs.cart.model import CartPendulumModel
from rigs.cart.observer import MEASUREMENT_MATRIX, LuenbergerObserver

LAB = load_config()
MODEL = CartPendulumModel.from_config(LAB.rig.plant)


@pytest.mark.parametrize("rate_hz", [400.0, 5000.0])
@pytest.mark.parametrize("poles", [[-10.0, -11.0, -12.0, -13.0], [-30.0, -32.0, -34.0, -36.0]])
def test_error_dynamics_eigenvalues_equal_the_design(rate_hz: float, poles: list[float]) -> None:
    obs = LuenbergerObserver(MODEL, poles, 1.0 / rate_hz)
    want = np.sort(np.exp(np.array(poles) / rate_hz))
    got = np.sort(np.linalg.eigvals(obs.error_matrix()).real)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert np.max(np.abs(np.linalg.eigvals(obs.error_matrix()).imag)) < 1e-9


def test_the_float_update_is_the_error_matrix() -> None:
    """Black-box: the plain-float update applied to unit errors reproduces A_d − L C A_d."""
    obs = LuenbergerObserver(MODEL, [-10, -11, -12, -13], 1 / 400)
    cols = []
    for i in range(4):
        obs.initialize([1.0 if j == i else 0.0 for j in range(4)])
        cols.append(obs.update(0.0, 0.0, 0.0))  # true state 0, so the estimate is the error
    np.testing.assert_allclose(np.array(cols).T, obs.error_matrix(), rtol=0, atol=1e-13)


def test_independent_ackermann_design_gives_the_same_characteristic_polynomial() -> None:
    """python-control's acker (single output x) against our scipy design: same error polynomial."""
    period = 1 / 400
    poles_z = np.exp(np.array([-10.0, -11.0, -12.0, -13.0]) * period)
    a, b = MODEL.linearized()
    a_d, _ = discretize(a, b, period)
    c_x = MEASUREMENT_MATRIX[:1]
    k = np.asarray(control.acker(a_d.T, (c_x @ a_d).T, poles_z)).reshape(1, 4)
    gain_x = np.hstack([k.T, np.zeros((4, 1))])  # L that only uses the cart measurement
    obs = LuenbergerObserver(MODEL, [-10.0, -11.0, -12.0, -13.0], period)
    poly_scipy = np.poly(obs.error_matrix())
    obs.set_gain(gain_x)
    poly_acker = np.poly(obs.error_matrix())
    np.testing.assert_allclose(poly_acker, poly_scipy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(poly_scipy, np.poly(poles_z), rtol=0, atol=1e-9)
    # and python-control's discretisation agrees with ours
    sysd = control.c2d(control.ss(a, b, np.eye(4), np.zeros((4, 1))), period, method="zoh")
    np.testing.assert_allclose(np.asarray(sysd.A), a_d, rtol=0, atol=1e-12)


def test_estimation_error_of_a_simulated_run_decays_at_the_designed_rate() -> None:
    """Fine encoders, no friction, LQR in the loop: the error follows (A_d − L C A_d)^k e₁ of the design."""
    cfg = load_config(
        overrides=[
            *THESIS,
            "sim.friction.enabled=false",
            "rig.encoders.cart_counts_per_m=1e8",
            "rig.encoders.pendulum_counts_per_rev=1073741824",
            "sim.daq.dac_bits=24",
            "trajectory.amplitude_m=0",
            "observer.initial_rates=[0.0, 0.0]",  # started at rest on purpose: its error is the subject
        ]
    )
    res = simulate(
        cfg, duration_s=1.5, controller="lqr", antistiction=False, initial_state=[0.0, 0.01, 0.05, 0.2]
    )
    est = np.column_stack(
        [res.field(n) for n in ("x_hat_m", "theta_hat_rad", "dx_hat_mps", "dtheta_hat_radps")]
    )
    err = est - res.true_state
    assert np.linalg.norm(err[0]) > 0.1  # the observer starts at rest while the plant moves
    f = LuenbergerObserver(MODEL, cfg.observer.poles, 1 / 400).error_matrix()
    pred = np.empty_like(err)
    pred[0] = err[0]
    for k in range(1, len(err)):
        pred[k] = f @ pred[k - 1]
    scale = np.linalg.norm(err[0])
    dev = np.linalg.norm(err - pred, axis=1)
    assert dev.max() < 0.02 * scale
    # the designed rate: after 1.5 s the error is down by the factor the poles give, not more slowly
    norm = np.linalg.norm(err, axis=1)
    assert norm[-1] < 1.2 * np.linalg.norm(pred[-1]) + 2e-5 * scale  # + model/sensor floor
    assert norm[-1] < scale * math.exp(-10.0 * 1.5) * 40  # e^{-10 t} times the near-repeated poles' t³ term


def test_bad_poles_are_refused() -> None:
    with pytest.raises(ConfigError, match="not stable"):
        load_config(overrides=["observer.poles=[-10, -11, 0, -13]"])
    with pytest.raises(ConfigError, match="4 values"):
        load_config(overrides=["observer.poles=[-10, -11]"])
    with pytest.raises(ConfigError):
        LuenbergerObserver(MODEL, [-1.0, 2.0, -3.0, -4.0], 1 / 400)
