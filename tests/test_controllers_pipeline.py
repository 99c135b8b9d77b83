"""ControlPipeline: validation before anything runs, determinism, reset, the record contract, faults."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cart_schema import CONTROL_FIELDS, FIELD_INDEX
from pinned import THESIS

from controllers.pipeline import ControlPipeline
from hw.sim import SimBackend
from labd.assembly import build_pipeline, schema_for
from labd.config import backend_setup, load_config
from labd.core.errors import ConfigError, ControllerFault, TrajectoryError
from rigs.cart.dla import CartDla
from rigs.cart.model import CartPendulumParams


def _run(pipe: ControlPipeline, n: int, cfg_overrides: tuple[str, ...] = ()) -> list[list[float]]:
    """Drive the pipeline with a real SimBackend (with friction) and return every record."""
    cfg = load_config(overrides=list(cfg_overrides))
    backend = SimBackend.from_setup(backend_setup(cfg))
    backend.configure(period_s=pipe.period_s)
    backend.arm()
    out = []
    prev = 0.0
    try:
        for k in range(n):
            s = backend.read()
            pipe.observe((s.counts[0], s.counts[1]), (prev,))
            v = max(-10.0, min(10.0, pipe.control(k * pipe.period_s)[0]))
            backend.write(v)
            prev = v
            out.append(list(pipe.record))
    finally:
        backend.close()
    return out


def test_record_layout_and_period() -> None:
    cfg = load_config(overrides=THESIS)
    pipe = build_pipeline(cfg)
    assert pipe.period_s == 1.0 / cfg.loop.rate_hz
    assert isinstance(pipe.record, list) and len(pipe.record) == len(CONTROL_FIELDS)
    assert all(v == 0.0 for v in pipe.record)


@pytest.mark.parametrize("controller", ["dla", "linear", "lqr"])
def test_same_inputs_give_bit_identical_records(controller: str) -> None:
    cfg = load_config()
    a = build_pipeline(cfg, controller=controller)
    kick = ("sim.initial.pendulum_angle_rad=0.02",)
    first = _run(a, 800, kick)
    a.reset()
    again = _run(a, 800, kick)
    fresh = _run(build_pipeline(cfg, controller=controller), 800, kick)
    assert first == again == fresh  # exact equality of every float
    # and the run did something: the cart moved and the law commanded voltage (in its own layout)
    index = {name: i for i, name in enumerate(schema_for(cfg, controller).control_fields)}
    x = [r[index["x_m"]] for r in first]
    assert max(abs(v) for v in x) > 1e-3
    assert max(abs(r[index["volts_cmd"]]) for r in first) > 0.01


def test_replay_from_logged_inputs_reproduces_the_records() -> None:
    """What replay --rerun does: feed the logged counts and applied volts back in."""
    cfg = load_config()
    live = build_pipeline(cfg)
    backend = SimBackend.from_setup(backend_setup(cfg))
    backend.configure(period_s=live.period_s)
    backend.arm()
    log = []
    prev = 0.0
    try:
        for k in range(400):
            s = backend.read()
            live.observe((s.counts[0], s.counts[1]), (prev,))
            (cmd,) = live.control(k * live.period_s)
            applied = max(-10.0, min(10.0, cmd))
            backend.write(applied)
            log.append((s.counts[0], s.counts[1], prev, k * live.period_s, list(live.record)))
            prev = applied
    finally:
        backend.close()
    replay = build_pipeline(cfg)
    for cart, pend, prev_v, t, rec in log:
        replay.observe((cart, pend), (prev_v,))
        replay.control(t)
        assert replay.record == rec


def test_counts_are_converted_with_the_rig_encoders() -> None:
    cfg = load_config(
        overrides=["rig.encoders.cart_zero_counts=1000", "rig.encoders.pendulum_zero_counts=-20"]
    )
    pipe = build_pipeline(cfg)
    pipe.observe((1000 + 2000, -20 + 1024), (0.0,))
    assert pipe.record[FIELD_INDEX["x_m"]] == pytest.approx(0.1)
    assert pipe.record[FIELD_INDEX["theta_rad"]] == pytest.approx(math.pi / 2)


def test_antistiction_feedforward_and_observer_input() -> None:
    """The command is law + V_ff; the observer sees the previous applied volts minus the previous V_ff."""
    cfg = load_config(overrides=THESIS)
    pipe = build_pipeline(cfg, controller="linear", antistiction=True)
    lin = {name: i for i, name in enumerate(schema_for(cfg, "linear").control_fields)}  # its own layout
    pipe.observe((0, 0), (0.0,))
    pipe.observer.initialize([0.0, 0.0, 0.02, 0.0])  # moving forward at 2 cm/s
    pipe.record[lin["dx_hat_mps"]] = 0.02
    (cmd,) = pipe.control(0.0)
    ff = pipe.record[lin["volts_antistiction"]]
    a = cfg.antistiction
    want = (a.coulomb_pos_n + (a.static_pos_n - a.coulomb_pos_n) * math.exp(-4.0)) / cfg.rig.plant.a4_n_per_v
    assert ff == pytest.approx(want, rel=1e-12)
    assert cmd == pipe.record[lin["volts_law"]] + ff
    # next observe: the model input is applied − V_ff
    est_before = list(pipe.observer.estimate)
    pipe.observe((0, 0), (cmd,))
    ref = pipe.observer
    expect = [sum(ref._f[i][j] * est_before[j] for j in range(4)) + ref._g[i] * (cmd - ff) for i in range(4)]
    assert pipe.observer.estimate == pytest.approx(expect, rel=1e-12, abs=1e-15)
    off = build_pipeline(cfg, antistiction=False)
    off.observe((0, 0), (0.0,))
    off.control(0.0)
    assert off.record[FIELD_INDEX["volts_antistiction"]] == 0.0 and not off.antistiction


def test_at_standstill_the_feedforward_ramps_to_breakaway_with_the_command() -> None:
    """Within the dead band V_ff = F_s·clip(u / knee, −1, 1) / A4 of the command u it adds to (the law's
    less the clamped d̂); knee 0 keeps the old 0 V; moving, the command does not matter."""
    from controllers.antistiction import FrictionFeedForward

    cfg = load_config()
    a, a4 = cfg.antistiction, cfg.rig.plant.a4_n_per_v
    knee = a.standstill_knee_v
    assert knee > 0  # the shipped lab cart breaks away at standstill
    ff = FrictionFeedForward(a, a4)
    assert ff.volts(0.0, 0.5 * knee) == pytest.approx(0.5 * a.static_pos_n / a4, rel=1e-12)
    assert ff.volts(0.0, -3.0 * knee) == pytest.approx(-a.static_neg_n / a4, rel=1e-12)
    assert ff.volts(0.0, 0.0) == 0.0
    assert ff.volts(0.02, -1.0) == ff.volts(0.02, 1.0) > 0.0
    assert FrictionFeedForward(a.model_copy(update={"standstill_knee_v": 0.0}), a4).volts(0.0, 1.0) == 0.0
    # in the pipeline the ramp follows law − d̂, the command it is added to: a cart 1 mm off at rest
    pipe = build_pipeline(cfg)
    slot = schema_for(cfg).control_fields.index("disturbance_v")
    pipe.observe((20, 0), (0.0,))
    pipe.record[slot] = 0.02  # as if the observer had estimated 20 mV
    (cmd,) = pipe.control(0.0)
    rec = pipe.record
    law, v_ff = rec[FIELD_INDEX["volts_law"]], rec[FIELD_INDEX["volts_antistiction"]]
    assert rec[FIELD_INDEX["dx_hat_mps"]] == 0.0 and abs(law - 0.02) > 0.01
    assert v_ff == pytest.approx(ff.volts(0.0, law - 0.02), rel=1e-12) and v_ff != 0.0
    assert cmd == pytest.approx(law + v_ff - 0.02, rel=1e-12)


@pytest.mark.parametrize(
    ("override", "error", "match"),
    [
        ("controller.dla.kdf=[[40, -50], [-50, 50]]", ConfigError, "not positive definite"),
        ("controller.dla.kdf=[[40, -50], [-40, 75]]", ConfigError, "symmetric"),
        ("lambda", ConfigError, "lambda"),
        ("controller.dla.beta=0", ConfigError, "beta"),
        ("observer.poles=[-10, -11, -12, 1]", ConfigError, "not stable"),
        ("trajectory.amplitude_m=0.3", TrajectoryError, "travel"),
        ("trajectory.omega_radps=6", TrajectoryError, "velocity"),
    ],
)
def test_bad_configuration_is_refused_before_anything_runs(override: str, error: type, match: str) -> None:
    if override == "lambda":
        override = "controller.dla.lambda=[0.85, -1.7]"
    with pytest.raises(error, match=match):
        build_pipeline(load_config(overrides=[override]))


def test_unknown_controller_is_refused() -> None:
    with pytest.raises(ConfigError, match="unknown controller"):
        build_pipeline(load_config(), controller="pid")


def test_singular_state_faults_and_non_finite_counts_never_give_nan() -> None:
    pipe = build_pipeline(load_config(overrides=THESIS))
    pipe.observe_state((0.0, 1.1), (0.0, 0.0))  # θ ≈ 63°: the (2.19) singularity of the lab constants
    with pytest.raises(ControllerFault, match="singularity"):
        pipe.control(0.0)
    assert all(math.isfinite(v) for v in pipe.record)


def test_reset_restores_the_initial_controller_state() -> None:
    cfg = load_config(overrides=[*THESIS, "controller.dla.coriolis=appendix"])
    pipe = build_pipeline(cfg)
    for k in range(5):
        pipe.observe_state((0.0, 0.002), (0.0, 0.3))
        pipe.control(k * pipe.period_s)
    law = pipe.law
    assert (law.kd11, law.kd12, law.kd22) != (40.0, -50.0, 75.0)  # type: ignore[attr-defined]
    pipe.reset()
    assert (law.kd11, law.kd12, law.kd22) == (40.0, -50.0, 75.0)  # type: ignore[attr-defined]
    assert law.theta_d_rad == 0.0 and law.dtheta_d_radps == 0.0  # type: ignore[attr-defined]
    assert pipe.observer.estimate == [0.0] * 4 and all(v == 0.0 for v in pipe.record)


def test_robust_variant_keeps_kd_in_its_box_where_the_thesis_law_faults() -> None:
    """Drive K_D hard along (2.20) with a swinging pendulum: robust stays in ±10 %, thesis faults."""
    over = [*THESIS, "controller.dla.coriolis=appendix"]
    plant = CartPendulumParams.from_config(load_config().rig.plant)
    robust = CartDla(plant, load_config(overrides=over).controller.dla)
    thesis = CartDla(plant, load_config(overrides=[*over, "controller.dla.variant=thesis"]).controller.dla)
    rec = [0.0] * len(CONTROL_FIELDS)
    kdf = np.array([40.0, -50.0, 75.0])
    faulted_at = None
    for k in range(4000):
        state = (0.0, 0.3 * math.sin(0.02 * k), 0.0, 6.0 * math.cos(0.02 * k))
        robust.command(*state, 0.0, 0.0, 0.0, 1 / 400, rec)
        kd = np.array([robust.kd11, robust.kd12, robust.kd22])
        assert np.all(np.abs(kd - kdf) <= 0.1 * np.abs(kdf) + 1e-9)
        assert kd[0] * kd[2] - kd[1] ** 2 >= 0.5 * 500 - 1e-9
        if faulted_at is None:
            try:
                thesis.command(*state, 0.0, 0.0, 0.0, 1 / 400, rec)
            except ControllerFault as err:
                assert "ran away" in str(err)
                faulted_at = k
    assert faulted_at is not None


@pytest.mark.parametrize("controller", ["dla", "linear", "lqr"])
def test_non_finite_input_faults_instead_of_commanding_nan(controller: str) -> None:
    pipe = build_pipeline(load_config(), controller=controller)
    pipe.observe((0, 0), (0.0,))
    pipe.control(0.0)
    pipe.observe((10, 1), (float("nan"),))  # a corrupted applied-voltage value reaches the observer
    with pytest.raises(ControllerFault, match=r"non-finite|not finite"):
        pipe.control(pipe.period_s)
