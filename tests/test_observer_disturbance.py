"""The disturbance-estimating observer (controllers/disturbance_observer.py, docs/observers.md).

Real closed loops on the simulator: a known constant push on the cart (``sim.disturbances``, newtons)
must show up in d̂ as push / A4 volts on the lab cart and as the push itself in newtons on the ideal
cart; compensating it must track far better than the Luenberger observer on the same run; a logged
run must rerun bit for bit; bad settings are refused in one line.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from cart_schema import CONTROL_FIELDS
from pinned import THESIS

from controllers.disturbance_observer import DisturbanceKalmanObserver
from labd.assembly import build_observer, build_pipeline, rig_model, schema_for
from labd.cli import main as labd_main
from labd.config import config_dir, load_config
from labd.core.errors import ConfigError
from labd.replay import rerun
from labd.simulate import ClosedLoopResult, simulate
from logs.plots import _disturbance_field
from logs.reader import open_log

KALMAN = 'observer.kind="disturbance-kalman"'
PUSH_N = 5.0  # a constant push on the cart from t = 1 s (N)
PUSH = f"sim.disturbances=[{{axis='x',start_s=1.0,end_s=1000.0,value={PUSH_N}}}]"
ONLY_PUSH = ["sim.friction.enabled=false", "antistiction.enabled=false", PUSH]


@pytest.fixture(scope="module")
def pushed() -> dict[str, ClosedLoopResult]:
    """The lab cart, 8 s at 400 Hz, friction off, a 5 N push: Luenberger and disturbance observer."""
    out = {}
    for kind in ("luenberger", "disturbance-kalman"):
        cfg = load_config(overrides=[*ONLY_PUSH, f'observer.kind="{kind}"'])
        out[kind] = simulate(cfg, duration_s=8.0, rate_hz=400.0)
    return out


def _rms_mm(res: ClosedLoopResult) -> float:
    return float(np.sqrt(np.mean(res.tracking_error_m**2)) * 1e3)


def test_the_estimate_converges_to_the_push_in_volts(pushed: dict[str, ClosedLoopResult]) -> None:
    res = pushed["disturbance-kalman"]
    assert res.fault is None
    a4 = load_config().rig.plant.a4_n_per_v
    d = res.field("disturbance_v")
    late = res.t_s >= 5.0
    assert np.mean(d[late]) == pytest.approx(PUSH_N / a4, rel=0.03)  # 1.006 V
    assert abs(np.mean(d[res.t_s < 0.9])) < 0.2  # before the push there is (almost) nothing to find
    # the command carries −d̂: cmd − law − anti-stiction = −d̂ (within the clamp)
    cmd, law = res.field("volts_cmd"), res.field("volts_law")
    np.testing.assert_allclose((cmd - law)[late], -d[late], atol=1e-12)


def test_compensating_it_tracks_far_better_than_luenberger(pushed: dict[str, ClosedLoopResult]) -> None:
    lu, dk = _rms_mm(pushed["luenberger"]), _rms_mm(pushed["disturbance-kalman"])
    assert "disturbance_v" not in pushed["luenberger"].control_fields
    assert dk < 0.2 * lu, (dk, lu)  # measured: ≈ 5 mm against ≈ 90 mm


def test_with_friction_the_estimate_is_the_coulomb_friction_in_volts() -> None:
    """Friction on, no anti-stiction: while the cart slides (|ẋ| > 2 cm/s, past the Stribeck hump) the
    lumped disturbance is −sign(ẋ)·F_c / A4 (the simulator's Coulomb levels, 2.5 N forward, 3.0 N back)."""
    cfg = load_config(overrides=[KALMAN, "antistiction.enabled=false"])
    res = simulate(cfg, duration_s=16.0, rate_hz=400.0)
    assert res.fault is None
    a4, fr = cfg.rig.plant.a4_n_per_v, cfg.sim.friction
    v, d = res.true_state[:, 2], res.field("disturbance_v")
    fwd, back = v > 0.02, v < -0.02
    assert fwd.sum() > 1000 and back.sum() > 200
    assert np.median(d[fwd]) == pytest.approx(-fr.coulomb_pos_n / a4, rel=0.05)  # −0.503 V
    assert np.median(d[back]) == pytest.approx(fr.coulomb_neg_n / a4, rel=0.05)  # +0.604 V


def test_a_second_rig_the_ideal_cart_estimates_newtons() -> None:
    cfg = load_config(
        config_dir() / "chapter3-cart.toml",
        overrides=["sim.exact_states=false", KALMAN, PUSH.replace(str(PUSH_N), "2.0")],
    )
    res = simulate(cfg, duration_s=5.0)
    assert res.fault is None
    d = res.field("disturbance_n")
    assert np.mean(d[res.t_s >= 3.0]) == pytest.approx(2.0, rel=0.02)


def test_ball_beam_gets_the_kalman_design_python_control_computes_in_newton_metres() -> None:
    cfg = load_config(config_dir() / "ball-beam.toml", overrides=[KALMAN])
    pipe = build_pipeline(cfg)
    obs = pipe.observer
    assert obs.n_disturbances == 1 and schema_for(cfg).control_fields[-1] == "disturbance_nm"
    assert np.max(np.abs(np.linalg.eigvals(obs.error_matrix()))) < 1.0
    # an independent design (python-control's dlqe, predictor form L_p = A_d L) gives the same filter
    import control

    gain_p, _, poles = control.dlqe(obs.a_d, np.eye(obs.a_d.shape[0]), obs.c, obs.q_d, obs.r)
    np.testing.assert_allclose(np.asarray(gain_p), obs.a_d @ obs.gain, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(obs.error_matrix())), np.sort_complex(poles), rtol=1e-9
    )


def test_luenberger_stays_the_default_and_its_schema_is_unchanged() -> None:
    from labd.config import ObserverConfig

    cfg = load_config(overrides=THESIS)
    assert ObserverConfig().kind == "luenberger"  # the schema's default (lab-cart.toml picks the Kalman)
    assert schema_for(cfg).control_fields == tuple(CONTROL_FIELDS)
    kalman = schema_for(load_config(overrides=[*THESIS, KALMAN])).control_fields
    assert kalman == (*CONTROL_FIELDS, "disturbance_v")


@pytest.fixture(scope="module")
def kalman_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dob") / "run.mcap"
    with contextlib.redirect_stdout(io.StringIO()) as buf:
        code = labd_main(
            ["run", "trajectory", "--fast", "--duration", "2", "--set", KALMAN, "--out", str(out), "--json"]
        )
    assert code == 0
    assert json.loads(buf.getvalue().strip().splitlines()[-1])["ticks"] == 800
    return out


def test_a_logged_run_reruns_bit_exact_and_logs_and_plots_the_estimate(kalman_log: Path) -> None:
    log = open_log(kalman_log)
    ticks = log.ticks()
    assert "disturbance_v" in log.schema.control_fields
    assert np.any(ticks["disturbance_v"] != 0)
    res = rerun(log)
    assert res.exact and res.max_abs_diff == 0.0
    assert res.field_max_abs_diff["disturbance_v"] == 0.0
    assert _disturbance_field(log, "volts") == "disturbance_v"
    changed = rerun(log, ["observer.kalman.disturbance_walk=20.0"])  # the rerun really uses the block
    assert not changed.exact


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ("observer.kalman.input_noise=0.0", "observer.kalman.input_noise: 0.0 is not > 0 (input units·√s"),
        ("observer.kalman.disturbance_walk=-1.0", "observer.kalman.disturbance_walk: -1.0 is not > 0"),
        ("observer.kalman.acceleration_noise=0.0", "observer.kalman.acceleration_noise: 0.0 is not > 0"),
        ('observer.kind="kalman"', "observer.kind"),
    ],
)
def test_bad_settings_are_refused_in_one_line(override: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[KALMAN, override])
    text = str(err.value)
    assert words in text and "\n" not in text


def test_an_unobservable_augmented_system_is_refused_naming_the_mode() -> None:
    """The cart seen through its pendulum encoder alone: its position (and the push) cannot be told apart."""
    cfg = load_config(overrides=[KALMAN])
    rig = rig_model(cfg)
    a, b = rig.linearized()
    with pytest.raises(ConfigError) as err:
        DisturbanceKalmanObserver(
            a,
            b,
            rig.measurement_matrix()[1:],
            [2 * np.pi / 4096],
            input_noise=0.05,
            acceleration_noise=0.1,
            disturbance_walk=2.0,
            period_s=1 / 400,
            state_names=["x_hat_m", "theta_hat_rad", "dx_hat_mps", "dtheta_hat_radps", "disturbance_v"],
        )
    text = str(err.value)
    assert "unobservable" in text and "Hautus rank 4 < 5" in text and "s = 0 1/s" in text
    assert "x_hat_m" in text and "\n" not in text
    # the rig's own sensors see every augmented state
    assert build_observer(cfg, rig, 1 / 400).n_disturbances == 1


@pytest.mark.parametrize("config", ["lab-cart.toml", "rolling-wheel.toml"])
def test_the_update_runs_on_plain_floats_left_to_right_and_agrees_with_the_matrix(config: str) -> None:
    """The tick's ẑ = [F G L] [ẑ; u; y] is summed in one fixed order (no BLAS, no FMA): bit for bit what
    a plain left-to-right loop on Python floats gives, for the carts' written-out size and, compiled, any
    other (the wheel's 13 columns)."""
    cfg = load_config(config_dir() / config, overrides=['observer.kind="disturbance-kalman"'])
    rig = rig_model(cfg)
    obs = build_observer(cfg, rig, 1.0 / cfg.loop.rate_hz)
    update = obs.design_products()["update"]
    m, p = obs.n_disturbances, obs.c.shape[0]
    obs.reset()
    obs.step([0.01 * (i + 1) for i in range(p)], [0.0] * m)
    rng = np.random.default_rng(3)
    for _ in range(20):
        z = [*obs.estimate, *obs.disturbance]
        u, y = rng.normal(size=m).tolist(), rng.normal(scale=0.01, size=p).tolist()
        v = [*z, *u, *y]
        want = []
        for row in update.tolist():  # the oracle: one product, then one sum at a time
            acc = row[0] * v[0]
            for a, b in zip(row[1:], v[1:], strict=True):
                acc += a * b
            want.append(acc)
        got = obs.step(y, u)
        assert [*got, *obs.disturbance] == want
        np.testing.assert_allclose(want, update @ np.asarray(v), rtol=1e-12, atol=1e-15)
    assert (update.shape[1] == 8) == (config == "lab-cart.toml")  # both paths were taken
    assert obs.compiled == (config == "rolling-wheel.toml")


def test_the_wheels_compiled_update_is_the_float_loop_bit_for_bit_over_a_run() -> None:
    """The rolling wheel's 13-column update, compiled, against the same observer on Python floats: 2000
    ticks fed back on themselves, every estimate bit-identical, and the compiled run twice the same."""
    cfg = load_config(config_dir() / "rolling-wheel.toml", overrides=['observer.kind="disturbance-kalman"'])
    rig = rig_model(cfg)
    k = cfg.observer.kalman
    a, b = rig.linearized()
    counts = [1.0 / abs(s.counts_per_unit) for s in rig.sensor_scales(cfg.rig.sensors)]

    def observer(compiled: bool) -> DisturbanceKalmanObserver:
        return DisturbanceKalmanObserver(
            a, b, rig.measurement_matrix(), counts, input_noise=k.input_noise,
            acceleration_noise=k.acceleration_noise, disturbance_walk=k.disturbance_walk,
            period_s=1.0 / cfg.loop.rate_hz, compiled=compiled,
        )  # fmt: skip

    def run(obs: DisturbanceKalmanObserver) -> list[list[float]]:
        rng = np.random.default_rng(11)
        obs.reset()
        out = []
        for t in range(2000):
            y = [0.1 * np.sin(0.01 * t + i) + rng.normal(scale=1e-3) for i in range(obs.c.shape[0])]
            u = rng.normal(scale=0.5, size=obs.n_disturbances).tolist()
            out.append([*obs.step(y, u), *obs.disturbance])
        return out

    fast, slow = observer(True), observer(False)
    assert fast.compiled and not slow.compiled
    want = run(slow)
    assert run(fast) == want
    assert run(fast) == want  # run to run
