"""The baselines behind the same interface: the appendix's linear feedback and the LQR."""

from __future__ import annotations

import control
import numpy as np
import pytest

from controllers.base import GAIN_TERMS, ControlLayout
from controllers.linear import LinearFeedback
from controllers.observer import discretize
from labd.assembly import build_pipeline
from labd.config import load_config
from labd.simulate import simulate
from rigs.cart.linear import LqrFeedback, lqr_gain
from rigs.cart.model import CartPendulumModel

LAB = load_config()
MODEL = CartPendulumModel.from_config(LAB.rig.plant)


def test_appendix_gains_stabilise_the_linearised_rig() -> None:
    a, b = MODEL.linearized()
    g = np.array(LAB.controller.linear.gains)  # on (x, ẋ, θ, θ̇)
    k = np.array([[g[0], g[2], g[1], g[3]]])  # on (x, θ, ẋ, θ̇); V = +k·x
    assert np.max(np.linalg.eigvals(a + b @ k).real) < 0


def test_lqr_gain_matches_python_control() -> None:
    period = 1 / 400
    k = lqr_gain(MODEL, LAB.controller.lqr.q_diag, LAB.controller.lqr.r, period)
    a, b = MODEL.linearized()
    a_d, b_d = discretize(a, b, period)
    k_ref, _, _ = control.dlqr(
        a_d, b_d, np.diag(LAB.controller.lqr.q_diag), np.array([[LAB.controller.lqr.r]])
    )
    np.testing.assert_allclose(k, np.asarray(k_ref), rtol=1e-8)
    assert np.max(np.abs(np.linalg.eigvals(a_d - b_d @ k))) < 1


def test_baselines_use_the_tracking_error() -> None:
    lay = ControlLayout(2, 1, record=GAIN_TERMS)
    rec = [0.0] * lay.size
    lin = LinearFeedback([1.0, 2.0, 3.0, 4.0])
    assert lin.command(0.3, 0.1, 0.5, 0.2, 0.1, 0.4, 9.0, 1 / 400, rec) == pytest.approx(
        1.0 * 0.2 + 2.0 * 0.1 + 3.0 * 0.1 + 4.0 * 0.2
    )
    # its gain terms in (x, θ, ẋ, θ̇) order: g_x (x − x_d), g_θ θ, g_ẋ (ẋ − ẋ_d), g_θ̇ θ̇
    np.testing.assert_allclose([rec[i] for i in lay.terms], [1.0 * 0.2, 3.0 * 0.1, 2.0 * 0.1, 4.0 * 0.2])
    lqr = LqrFeedback(MODEL, [2500.0, 100.0, 0.0, 0.0], 1.0, 1 / 400)
    assert lqr.command(0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 1 / 400, rec) == 0.0
    assert all(rec[i] == 0.0 for i in lay.terms)  # on the reference at rest: every term 0


@pytest.mark.parametrize("controller", ["linear", "lqr"])
def test_baselines_track_with_antistiction_under_friction(controller: str) -> None:
    res = simulate(LAB, controller=controller, antistiction=True, duration_s=30.0)
    assert res.fault is None and not res.diverged
    assert res.rms_error_m < 0.03
    ff = res.field("volts_antistiction")
    assert np.count_nonzero(ff) > 0  # the same anti-stiction option acts for the baselines


def test_pipeline_builds_every_law() -> None:
    for kind in ("dla", "linear", "lqr"):
        assert build_pipeline(LAB, controller=kind).controller_name == kind
