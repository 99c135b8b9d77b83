"""The DLA law against the thesis: the appendix code, the generic law, Chapter 3 (Table 3.2, robustness)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from cart_schema import CONTROL_FIELDS
from dla_appendix_code import appendix_dla
from pinned import THESIS

from controllers.base import I_C3, I_DDTHETA_D, I_DELTA, I_F1, I_F2, I_U1, I_U2
from controllers.dla import DlaLaw, StabilisedModel, radial_kd_scale
from labd.config import config_dir, load_config
from labd.core.errors import ControllerFault
from labd.simulate import simulate
from rigs.cart.dla import CartDla, cart_law_from_config
from rigs.cart.model import CartPendulumModel, CartPendulumParams

LAB = load_config(overrides=THESIS)
PARAMS = CartPendulumParams.from_config(LAB.rig.plant)
CHAPTER3 = config_dir() / "chapter3-cart.toml"


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-12)


def _random_case(rng: np.random.Generator, kdf: np.ndarray, spread: float = 0.05) -> tuple:
    kd = kdf * (1.0 + spread * rng.uniform(-1, 1, (2, 2)))
    kd = 0.5 * (kd + kd.T)
    thd, dthd = rng.uniform(-0.1, 0.1, 2)
    state = rng.uniform([-0.2, -0.15, -0.5, -1.0], [0.45, 0.15, 0.5, 1.0])
    t = rng.uniform(0.0, 60.0)
    a, w = 0.2, 0.25
    desired = (a * (1 - math.cos(w * t)), a * w * math.sin(w * t), a * w * w * math.cos(w * t))
    return kd, float(thd), float(dthd), state, desired


def test_appendix_variant_matches_the_appendix_code_on_1000_states() -> None:
    cfg = load_config(overrides=[*THESIS, "controller.dla.coriolis=appendix"])
    rng = np.random.default_rng(2026)
    worst = dict.fromkeys(("dkd1", "dkd2", "dkd3", "u2", "ddthetad"), 0.0)
    for _ in range(1000):
        kd, thd, dthd, st, des = _random_case(rng, np.array(cfg.controller.dla.kdf))
        law = cart_law_from_config(PARAMS, cfg.controller.dla)
        law.kd, law.q_d_u, law.dq_d_u = kd.copy(), np.array([thd]), np.array([dthd])
        out = law.step(st[:2], st[2:], des[0:1], des[1:2], des[2:3], 1 / 400)
        ref = appendix_dla(*st, *des, thd, dthd, kd[0, 0], kd[0, 1], kd[1, 1])
        mine = {
            "dkd1": out.kd_dot[0, 0],
            "dkd2": out.kd_dot[0, 1],
            "dkd3": out.kd_dot[1, 1],
            "u2": out.u2[0] * law.b,
            "ddthetad": out.ddq_d[1],
        }
        for k in worst:
            worst[k] = max(worst[k], _rel(mine[k], ref[k]) if ref[k] != 0 else abs(mine[k]))
    assert max(worst.values()) < 1e-9, worst


def test_physical_model_differs_from_the_appendix_only_by_the_extra_coriolis_entry() -> None:
    """Without C[1,1] = m_p l²θ̇/3 the K_D rates differ from the appendix — the quirk is real."""
    rng = np.random.default_rng(7)
    kd, thd, dthd, st, des = _random_case(rng, np.array(LAB.controller.dla.kdf))
    st[3] = 0.8
    law = cart_law_from_config(PARAMS, LAB.controller.dla, coriolis="physical")
    law.kd, law.q_d_u, law.dq_d_u = kd.copy(), np.array([thd]), np.array([dthd])
    out = law.step(st[:2], st[2:], des[0:1], des[1:2], des[2:3], 1 / 400)
    ref = appendix_dla(*st, *des, thd, dthd, kd[0, 0], kd[0, 1], kd[1, 1])
    assert _rel(out.kd_dot[1, 1], ref["dkd3"]) > 1e-3
    assert _rel(out.u2[0] * law.b, ref["u2"]) < 1e-12  # u2 (5.32) does not involve C


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("coriolis", ["physical", "appendix"])
@pytest.mark.parametrize("config", ["lab-cart", "chapter3-cart"])
def test_cart_specialisation_agrees_with_the_generic_law(integrator: str, coriolis: str, config: str) -> None:
    cfg = load_config(
        config_dir() / f"{config}.toml",
        overrides=[
            f"controller.dla.integrator={integrator}",
            f"controller.dla.coriolis={coriolis}",
            *(THESIS if config == "lab-cart" else []),  # the tuned set's K_Df starts nearer (2.19)'s pivot
        ],
    )
    dla = cfg.controller.dla
    params = CartPendulumParams.from_config(cfg.rig.plant)
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(300):
        kd, thd, dthd, st, des = _random_case(rng, np.array(dla.kdf), spread=0.03)
        fast, gen = CartDla(params, dla), cart_law_from_config(params, dla)
        fast.kd11, fast.kd12, fast.kd22 = kd[0, 0], kd[0, 1], kd[1, 1]
        fast.theta_d_rad, fast.dtheta_d_radps = thd, dthd
        gen.kd, gen.q_d_u, gen.dq_d_u = kd.copy(), np.array([thd]), np.array([dthd])
        rec = [0.0] * len(CONTROL_FIELDS)
        volts = fast.command(*st, *des, 1 / 400, rec)
        o = gen.step(st[:2], st[2:], des[0:1], des[1:2], des[2:3], 1 / 400)
        b = gen.b
        pairs = [
            (volts, o.command[0]),
            (rec[I_U1], o.u1[0] * b),
            (rec[I_U2], o.u2[0] * b),
            (rec[I_F1], o.f1[0] * b),
            (rec[I_F2], o.f2[0] * b),
            (rec[I_DDTHETA_D], o.ddq_d[1]),
            (rec[I_C3], o.c3),
            (rec[I_DELTA], o.delta),
            (fast.kd11, gen.kd[0, 0]),
            (fast.kd12, gen.kd[0, 1]),
            (fast.kd22, gen.kd[1, 1]),
            (fast.theta_d_rad, gen.q_d_u[0]),
            (fast.dtheta_d_radps, gen.dq_d_u[0]),
        ]
        worst = max(worst, *(_rel(a, c) if abs(c) > 1e-9 else abs(a - c) for a, c in pairs))
    assert worst < 1e-9


def test_first_matching_equation_is_satisfied_and_cbar_is_unactuated_only() -> None:
    rng = np.random.default_rng(3)
    law = cart_law_from_config(PARAMS, LAB.controller.dla)
    model = CartPendulumModel(PARAMS)
    for _ in range(50):
        kd, _, _, st, des = _random_case(rng, np.array(LAB.controller.dla.kdf))
        law.reset()
        law.kd = kd.copy()
        out = law.step(st[:2], st[2:], des[0:1], des[1:2], des[2:3], 1 / 400)
        p = kd @ np.linalg.inv(model.mass_matrix(st[:2]) / law.b)
        x = -out.cbar + np.vstack([out.f1m, np.zeros((1, 2))])
        lhs = p @ x + x.T @ p.T
        rhs = -law.beta * (kd - law.kdf)
        np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-9 * np.abs(rhs).max())
        assert out.cbar[0, 0] == out.cbar[0, 1] == out.cbar[1, 0] == 0.0


def test_generic_law_runs_a_three_dof_model() -> None:
    """n = 3, m = 1 (a cart with a double pendulum): (2.19) is again exactly determined (6 = 3 + 3)."""

    class CartDoublePendulum:
        n, m = 3, 1

        def mass_matrix(self, q: np.ndarray) -> np.ndarray:
            c1, c2, c12 = math.cos(q[1]), math.cos(q[2]), math.cos(q[1] - q[2])
            return np.array(
                [[3.0, -0.5 * c1, -0.2 * c2], [-0.5 * c1, 0.4, 0.1 * c12], [-0.2 * c2, 0.1 * c12, 0.1]]
            )

        def coriolis_matrix(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
            s1, s2, s12 = math.sin(q[1]), math.sin(q[2]), math.sin(q[1] - q[2])
            return np.array(
                [
                    [0, 0.5 * s1 * dq[1], 0.2 * s2 * dq[2]],
                    [0, 0, 0.1 * s12 * dq[2]],
                    [0, -0.1 * s12 * dq[1], 0],
                ]
            )

        def damping_matrix(self) -> np.ndarray:
            return np.diag([2.0, 0.01, 0.01])

        def gravity_vector(self, q: np.ndarray) -> np.ndarray:
            return np.array([0.0, -4.9 * math.sin(q[1]), -2.0 * math.sin(q[2])])

        def input_matrix(self) -> np.ndarray:
            return np.array([[2.0], [0.0], [0.0]])

    class ZeroStabiliser:
        def u2(
            self, q: np.ndarray, dq: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray, dd: np.ndarray
        ) -> np.ndarray:
            return -np.array([0.3 * dq[1], 0.3 * dq[2]])

    kdf = np.array([[40.0, -5.0, -2.0], [-5.0, 30.0, 1.0], [-2.0, 1.0, 20.0]])
    law = DlaLaw(
        StabilisedModel(CartDoublePendulum(), ZeroStabiliser()),
        kdf=kdf,
        lam=[1, 1, 1],
        gamma=0.5,
        alpha1=1.0,
        beta=-50.0,
    )
    law.kd = kdf * 1.02
    out = law.step(np.array([0.1, 0.05, -0.03]), np.array([0.2, 0.3, -0.1]), [0.0], [0.0], [0.0], 1e-3)
    model = CartDoublePendulum()
    p = law.kdf * 1.02 @ np.linalg.inv(model.mass_matrix(np.array([0.1, 0.05, -0.03])) / 2.0)
    x = -out.cbar + np.vstack([out.f1m, np.zeros((2, 3))])
    np.testing.assert_allclose(p @ x + x.T @ p.T, 50.0 * (law.kdf * 0.02), atol=1e-9)
    assert np.all(out.cbar[0, :] == 0) and np.all(np.isfinite(out.command))
    # robust scaling for n > 2 keeps K_D in the box and positive definite
    assert np.all(np.abs(law.kd - kdf) <= 0.1 * np.abs(kdf) + 1e-12)
    assert np.min(np.linalg.eigvalsh(law.kd)) > 0


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("variant", ["robust", "thesis"])
@pytest.mark.parametrize("config", ["lab-cart", "chapter3-cart"])
def test_the_compiled_cart_tick_is_the_readable_one_bit_for_bit(
    integrator: str, variant: str, config: str
) -> None:
    """rigs.cart.kernels.dla_tick against CartDla's readable tick (``compiled=False``), which the generic
    law and the appendix code hold above: the same command, record and state to the bit over 400
    ticks of states spread about K_Df (the robust guard scaling K_D back included), the appendix's C₂₂
    too; where the readable tick faults (the singularity, the thesis variant's runaway) the compiled one
    raises the same message and keeps its state."""
    cfg = load_config(
        config_dir() / f"{config}.toml",
        overrides=[f"controller.dla.integrator={integrator}", f"controller.dla.variant={variant}"],
    )
    params = CartPendulumParams.from_config(cfg.rig.plant)
    rng = np.random.default_rng(5)
    faults = 0
    for coriolis in ("physical", "appendix"):
        dla = cfg.controller.dla.model_copy(update={"coriolis": coriolis})
        fast, ref = CartDla(params, dla), CartDla(params, dla, compiled=False)
        assert fast.compiled and not ref.compiled
        for k in range(400):
            kd, thd, dthd, st, des = _random_case(rng, np.array(dla.kdf), spread=0.6 if k % 4 == 0 else 0.05)
            for law in (fast, ref):
                law.kd11, law.kd12, law.kd22 = kd[0, 0], kd[0, 1], kd[1, 1]
                law.theta_d_rad, law.dtheta_d_radps = thd, dthd
            rec_f, rec_r = [0.0] * len(CONTROL_FIELDS), [0.0] * len(CONTROL_FIELDS)
            state = (*st[:1], st[1] * (8.0 if k % 50 == 7 else 1.0), *st[2:])  # now and then near θ ≈ 63°
            try:
                v_ref = ref.command(*state, *des, 1 / 400, rec_r)
            except ControllerFault as err:
                faults += 1
                with pytest.raises(ControllerFault, match=re.escape(str(err))):
                    fast.command(*state, *des, 1 / 400, rec_f)
                assert (fast.kd11, fast.kd12, fast.kd22) == (kd[0, 0], kd[0, 1], kd[1, 1])
                continue
            v_fast = fast.command(*state, *des, 1 / 400, rec_f)
            assert v_fast == v_ref and rec_f == rec_r
            assert (fast.kd11, fast.kd12, fast.kd22, fast.theta_d_rad, fast.dtheta_d_radps) == (
                ref.kd11, ref.kd12, ref.kd22, ref.theta_d_rad, ref.dtheta_d_radps
            )  # fmt: skip
    assert faults > 0  # the fault path was taken


@pytest.mark.parametrize("law_kind", ["cart", "generic"])
def test_singularity_of_the_first_matching_equation_faults_cleanly(law_kind: str) -> None:
    """2·kd11·l + 3·kd12·cosθ = 0 at θ ≈ 63° for the lab constants: a clear fault, never NaN."""
    length = PARAMS.pendulum_length_m
    theta_sing = math.acos(2 * 40.0 * length / (3 * 50.0))
    assert 1.08 < theta_sing < 1.12
    for theta in (theta_sing, theta_sing + 1e-3, theta_sing - 0.01):
        state = (0.0, theta, 0.0, 0.0)
        if law_kind == "cart":
            law = CartDla(PARAMS, LAB.controller.dla)
            rec = [0.0] * len(CONTROL_FIELDS)
            with pytest.raises(ControllerFault, match="singularity"):
                law.command(*state, 0.0, 0.0, 0.0, 1 / 400, rec)
            assert all(math.isfinite(v) for v in rec)
        else:
            gen = cart_law_from_config(PARAMS, LAB.controller.dla)
            with pytest.raises(ControllerFault, match="singularity"):
                gen.step(np.array(state[:2]), np.array(state[2:]), [0.0], [0.0], [0.0], 1 / 400)
    # well away from it the law is finite
    rec = [0.0] * len(CONTROL_FIELDS)
    assert math.isfinite(CartDla(PARAMS, LAB.controller.dla).command(0.0, 0.8, 0, 0, 0, 0, 0, 1 / 400, rec))


def test_radial_scale_keeps_the_box_the_direction_and_positive_definiteness() -> None:
    kf = (40.0, -50.0, 75.0)
    rng = np.random.default_rng(5)
    for _ in range(2000):
        dev = tuple(rng.normal(0, 20, 3))
        s = radial_kd_scale(kf, dev, 0.1, 0.5)
        assert 0.0 <= s <= 1.0
        k = [f + s * d for f, d in zip(kf, dev, strict=True)]
        assert all(abs(k[i] - kf[i]) <= 0.1 * abs(kf[i]) + 1e-9 for i in range(3))
        assert k[0] * k[2] - k[1] ** 2 >= 0.5 * (40 * 75 - 2500) - 1e-9
    assert radial_kd_scale(kf, (1.0, -1.0, 1.0), 0.1, 0.5) == 1.0


def test_chapter3_reproduces_table_3_2_and_settles_onto_the_trajectory() -> None:
    """Ideal-force cart, θ̇(0) = 15 rad/s, 80 s: Table 3.2's δ, c1, c2 = c4, c3; then |x − x_d| < 1.5 cm."""
    cfg = load_config(CHAPTER3)
    assert cfg.sim.initial.pendulum_rate_radps == 15.0
    res = simulate(cfg, exact_states=True)
    assert res.fault is None
    delta = res.field("bound_delta")
    assert int(np.argmax(delta)) == 0  # the largest δ is at the start
    assert delta.max() == pytest.approx(23.3836, abs=5e-4)
    assert res.field("bound_c1")[0] == pytest.approx(100.0, abs=0.05)
    assert res.field("bound_c2")[0] == pytest.approx(750.1, abs=0.2)
    assert res.field("bound_c3").min() == pytest.approx(129.97, rel=0.01)
    last = res.t_s >= res.t_s[-1] - 20.0
    assert np.max(np.abs(res.tracking_error_m[last])) < 0.015
    assert np.all(np.isfinite(res.records))


@pytest.mark.parametrize("mass_factor", [1.5, 0.5])
def test_chapter3_robust_to_50_percent_pendulum_mass_error(mass_factor: float) -> None:
    """±50 % pendulum mass in the controller's model only, x_d = 0: the kick is rejected, back to 0."""
    m = 1.5 * mass_factor
    cfg = load_config(
        CHAPTER3,
        overrides=[
            f"rig.plant.pendulum_mass_kg={m}",
            f"rig.plant.pendulum_inertia_kgm2={m * 0.7**2 / 3}",
            "trajectory.amplitude_m=0",
        ],
    )
    assert cfg.sim.plant.pendulum_mass_kg == 1.5
    res = simulate(cfg, duration_s=60.0, exact_states=True)
    assert res.fault is None
    assert res.summary["max_abs_x_m"] > 1.0  # the 15 rad/s kick really moved the cart
    last = res.t_s >= 55.0
    assert np.max(np.abs(res.x_m[last])) < 0.01
    assert np.max(np.abs(res.theta_rad[last])) < 1e-3


def test_linear_law_has_no_dla_fields() -> None:
    from labd.assembly import build_pipeline

    pipe = build_pipeline(LAB, controller="linear")
    pipe.observe((100, 3), (0.0,))
    pipe.control(0.5)
    lay = pipe.layout
    assert lay.kd == lay.s == lay.u1 == lay.u2 == lay.f1 == lay.f2 == lay.bound == ()
    # its gain terms, (x, θ, ẋ, θ̇) order, sum to its command (to rounding: the law sums them itself)
    terms = [pipe.record[i] for i in lay.terms]
    assert len(terms) == 4 and terms[0] != 0.0
    assert sum(terms) == pytest.approx(pipe.record[lay.law[0]], rel=1e-12)


def test_rk4_integrates_the_controller_state_more_accurately_than_euler() -> None:
    """One tick with the plant state held: RK4's (K_D, θ_d, θ̇_d) is far closer to a fine reference."""
    period = 1 / 400
    q, dq = np.array([0.05, 0.05]), np.array([0.1, 2.0])
    spec = (np.array([0.04]), np.array([0.05]), np.array([0.0125]))

    def start(integrator: str) -> DlaLaw:
        cfg = load_config(
            overrides=[*THESIS, "controller.dla.coriolis=appendix", f"controller.dla.integrator={integrator}"]
        )
        law = cart_law_from_config(PARAMS, cfg.controller.dla)
        law.kd = np.array([[41.0, -51.0], [-51.0, 77.0]])
        law.q_d_u, law.dq_d_u = np.array([0.02]), np.array([0.3])
        return law

    ref = start("euler")
    z = (ref.kd.copy(), ref.q_d_u.copy(), ref.dq_d_u.copy())
    n = 2000
    for _ in range(n):
        r = ref._rates(z, q, dq, spec)
        z = (z[0] + period / n * r[0], z[1] + period / n * r[1], z[2] + period / n * r[2])
    errs = {}
    for integ in ("euler", "rk4"):
        law = start(integ)
        law.step(q, dq, *spec, period)
        errs[integ] = max(
            np.abs(law.kd - z[0]).max(), abs(law.q_d_u[0] - z[1][0]), abs(law.dq_d_u[0] - z[2][0])
        )
    assert errs["rk4"] < 1e-2 * errs["euler"]
