"""The observers for a rig that moves far from one operating point (controllers/observer_scheduled.py,
controllers/observer_extended.py), on the ball and beam whose ball travels the beam.

The reference is the true plant (3.3) itself: a cascade law (not the thesis's: it only has to move the
ball along the beam, cheaply) drives it by RK4 over 8 s from r = 0.1 m to 0.3 m, the encoder and the
12-bit analog channel quantise its exact positions as the simulator does (a floor), and each observer
gets those counts and the previous tick's torque, as the control pipeline gives them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from rig_closed_loop import ClosedLoop, run

from controllers.config import ExtendedObserverParams, ScheduledObserverParams
from controllers.observer import LinearObserver
from controllers.observer_extended import ExtendedObserver
from controllers.observer_scheduled import ScheduledObserver
from labd.config import config_dir, load_config
from labd.core.errors import ConfigError
from rigs.ball_beam import BallBeamRig, BallBeamSensors, BallCosineTrajectory

RIG = BallBeamRig()
PERIOD_S = 1e-3
POLES = [-20.0, -22.0, -24.0, -26.0]  # configs/ball-beam.toml
SENSORS = BallBeamSensors()
SETTLED = 2000  # ticks: the estimates compared after 2 s


@pytest.fixture(scope="module")
def travel() -> ClosedLoop:
    """The ball carried from 0.1 m towards 0.3 m: θ_ref from a PD on r, the beam by a PD plus its gravity."""
    traj = BallCosineTrajectory(0.1, 0.4)
    g = RIG.p.gravity_mps2

    def law(t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        theta_ref = 7.0 / (5.0 * g) * ((q[1] - traj.sample(t)[0]) + 1.5 * dq[1])  # r̈ ≈ −5/7 g θ
        return np.array([RIG.gravity_vector(q)[0] + 200.0 * (theta_ref - q[0]) - 20.0 * dq[0]])

    res = run(RIG, law, np.array([0.0, 0.1]), np.zeros(2), 8.0, 1.0 / PERIOD_S)
    assert res.q[:, 1].max() > 0.27  # the ball went far from r = 0 (the beam's inertia +33 % there)
    return res


def _estimates(observer: object, res: ClosedLoop) -> np.ndarray:
    """Feed the counts of the exact positions and the previous torque; the estimates, one row per tick."""
    scales = RIG.sensor_scales(SENSORS)
    observer.reset()  # type: ignore[attr-defined]
    out = []
    for i in range(len(res.t_s)):
        y = [s.value(s.counts(float(v))) for s, v in zip(scales, res.q[i], strict=True)]
        u = [float(res.u[i - 1, 0])] if i else [0.0]
        out.append(observer.step(y, u))  # type: ignore[attr-defined]
    return np.asarray(out)


def _rms_errors(est: np.ndarray, res: ClosedLoop) -> np.ndarray:
    """RMS of (θ̂ − θ, r̂ − r, θ̂̇ − θ̇, r̂̇ − ṙ) after :data:`SETTLED`."""
    err = est - np.hstack([res.q, res.dq])
    return np.asarray(np.sqrt(np.mean(err[SETTLED:] ** 2, axis=0)))


def test_scheduled_observer_is_the_luenberger_observer_at_each_design_point() -> None:
    obs = ScheduledObserver.for_rig(RIG, POLES, PERIOD_S, ScheduledObserverParams())
    assert obs.axis == 1 and obs.grid == pytest.approx(np.linspace(-0.5, 0.5, 9))  # r over the beam
    at_zero = LinearObserver(*RIG.linearized(), RIG.measurement_matrix(), POLES, PERIOD_S)
    w0 = obs.map_at(0.0)
    np.testing.assert_allclose(w0[:, :4], at_zero._fm, atol=1e-12)  # the r = 0 design is today's
    np.testing.assert_allclose(w0[:, 4:5], at_zero._gm, atol=1e-12)
    np.testing.assert_allclose(w0[:, 5:7], at_zero.gain, atol=1e-12)
    np.testing.assert_allclose(w0[:, 7], 0.0, atol=1e-15)  # r = 0, τ = 0 is an equilibrium
    want = sorted(math.exp(p * PERIOD_S) for p in POLES)
    for s, gain in zip(obs.grid, obs.gains, strict=True):
        q0 = np.array([0.0, s])
        u0 = RIG.gravity_vector(q0)[:1]  # the torque that holds the ball at s
        lin = LinearObserver(*RIG.linearized(q0, u0), RIG.measurement_matrix(), POLES, PERIOD_S)
        lin.set_gain(gain)
        assert sorted(np.linalg.eigvals(lin.error_matrix()).real) == pytest.approx(want, abs=1e-9)
    # the ball held at rest at a design point is a fixed point of the update
    q0 = np.array([0.0, 0.25])
    x0 = np.concatenate([q0, np.zeros(2)])
    obs.initialize(x0)
    np.testing.assert_allclose(obs.step(q0, RIG.gravity_vector(q0)[:1]), x0, atol=1e-12)
    # between design points the update is the blend of its neighbours'
    np.testing.assert_allclose(obs.map_at(0.3), 0.6 * obs.maps[6] + 0.4 * obs.maps[7], atol=1e-15)


@pytest.fixture(scope="module")
def errors(travel: ClosedLoop) -> dict[str, np.ndarray]:
    """RMS estimation errors of each observer over the travel (one pass each, shared by the tests)."""
    ekf = ExtendedObserverParams(process_noise=[1.0, 0.01])
    observers = {
        "luenberger": LinearObserver(*RIG.linearized(), RIG.measurement_matrix(), POLES, PERIOD_S),
        "scheduled": ScheduledObserver.for_rig(RIG, POLES, PERIOD_S, ScheduledObserverParams()),
        "extended": ExtendedObserver.for_rig(RIG, RIG.sensor_scales(SENSORS), PERIOD_S, ekf),
        "extended, no mid-count": ExtendedObserver.for_rig(
            RIG, RIG.sensor_scales(SENSORS), PERIOD_S, ekf.model_copy(update={"mid_count": False})
        ),
    }
    out = {k: _rms_errors(_estimates(o, travel), travel) for k, o in observers.items()}
    out["extended covariance"] = observers["extended"].covariance  # type: ignore[attr-defined]
    return out


@pytest.mark.slow
def test_extended_observer_follows_the_plant_along_the_beam_better_than_luenberger(
    errors: dict[str, np.ndarray],
) -> None:
    """The EKF on (3.3) against the Luenberger observer linearised at r = 0 and the one rescheduled on r.

    Measured (θ mrad, r mm, θ̇ mrad/s, ṙ mm/s): Luenberger 1.05, 0.110, 2.7, 0.65; scheduled the same to 1 %;
    extended (configs/ball-beam.toml's noise) 0.49, 0.011, 10.6, 0.50. A floored count reads low by half
    a count on average: 0.77 mrad on the beam's 1.53 mrad count, which the Luenberger observers keep; the
    EKF measures from the middle of the count.
    """
    lue, sch, ekf = errors["luenberger"], errors["scheduled"], errors["extended"]
    count_rad = 2.0 * math.pi / SENSORS.beam_counts_per_rev
    assert lue[0] > count_rad / 2.0  # the floor's bias and more
    assert sch[0] == pytest.approx(lue[0], rel=0.05) and sch[1] == pytest.approx(lue[1], rel=0.05)
    assert ekf[0] < 0.6 * lue[0]  # the beam angle
    assert ekf[1] < 0.2 * lue[1]  # the ball's position
    assert ekf[3] < 0.9 * lue[3]  # the ball's speed
    # the beam's rate is noisier (10.6 against 2.7 mrad/s): the process noise on θ, 1 rad/s² per √Hz, is
    # what keeps the run alive with the ball's mass 20 % off in the model (docs/rigs.md)
    assert ekf[2] < 0.02


@pytest.mark.slow
def test_the_extended_observers_gain_in_estimation_is_the_mid_count(errors: dict[str, np.ndarray]) -> None:
    """Without measuring from the middle of the count the EKF estimates θ and r no better than the
    Luenberger observer: on an exact model with the ball moving slowly, the estimate's gain is the
    measurement model, not the nonlinear prediction (the closed loop's numbers: docs/rigs.md)."""
    lue, bare = errors["luenberger"], errors["extended, no mid-count"]
    assert bare[0] == pytest.approx(lue[0], rel=0.05)
    assert bare[1] == pytest.approx(lue[1], rel=0.2)


@pytest.mark.slow
def test_extended_observer_covariance_stays_positive_definite(errors: dict[str, np.ndarray]) -> None:
    cov = errors["extended covariance"]  # after the 8 s travel
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0
    # the sensed coordinates end known to within their counts' spread (Δ²/12), from many counts
    assert cov[1, 1] < (1.0 / SENSORS.ball_counts_per_m) ** 2 / 12.0


@pytest.mark.parametrize("substeps", [1, 2])
def test_the_compiled_ekf_is_the_readable_one_to_1e_12_and_repeats_bit_for_bit(
    travel: ClosedLoop, substeps: int
) -> None:
    """The compiled tick (controllers.observer_extended_kernel) against the reference methods on the
    ball's travel (3 s of counts): estimates and covariance within 1e-12; a second compiled pass after a
    reset, bit for bit the first."""
    ekf = ExtendedObserverParams(process_noise=[1.0, 0.01], substeps=substeps)
    compiled = ExtendedObserver.for_rig(RIG, RIG.sensor_scales(SENSORS), PERIOD_S, ekf)
    steps = [1.0 / s.counts_per_unit for s in RIG.sensor_scales(SENSORS)]
    reference = ExtendedObserver(
        RIG, PERIOD_S, [1.0, 0.01], [s / math.sqrt(12.0) for s in steps], steps, substeps, compiled=False
    )
    assert compiled.compiled and not reference.compiled
    k = 3000
    part = ClosedLoop(travel.t_s[:k], travel.q[:k], travel.dq[:k], travel.u[:k], travel.aux[:k])
    fast, slow = _estimates(compiled, part), _estimates(reference, part)
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-12)
    np.testing.assert_allclose(compiled.covariance, reference.covariance, rtol=0, atol=1e-12)
    cov = compiled.covariance.copy()
    np.testing.assert_array_equal(_estimates(compiled, part), fast)
    np.testing.assert_array_equal(compiled.covariance, cov)


def test_the_compiled_ekf_of_the_rolling_wheel_is_its_readable_one() -> None:
    """Any rig with model kernels, three axes and two inputs here: the wheel rolling upright at
    ψ̇ = v/R (Table 4.1) with a small wobble and torques, measured on its encoders, 1 s at 500 Hz."""
    from rigs.rolling_wheel import RollingWheelRig, RollingWheelSensors

    rig, period = RollingWheelRig(), 2e-3
    step = 2.0 * math.pi / RollingWheelSensors().counts_per_rev
    args = (rig, period, [1.0, 1.0, 1.0], [step / math.sqrt(12.0)] * 3, [step] * 3)
    compiled, reference = ExtendedObserver(*args), ExtendedObserver(*args, compiled=False)
    assert compiled.compiled
    rate = 10.0 * 0.5 * math.sqrt(2.0) / 0.5
    for k in range(500):
        t = k * period
        y = [step * math.floor(v / step) for v in (rate * t, 0.01 * math.sin(3.0 * t), math.pi / 4 + 0.1 * t)]
        u = [0.05 * math.cos(2.0 * t), 0.02 * math.sin(t)]
        fast, slow = compiled.step(y, u), reference.step(y, u)
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-12)
    np.testing.assert_allclose(compiled.covariance, reference.covariance, rtol=0, atol=1e-12)


def test_the_carts_compiled_prediction_is_its_numpy_ekf_bit_for_bit() -> None:
    """The carts have no model kernels: their EKF compiles the prediction alone (rigs.cart.kernels), whose
    element-wise arithmetic is the numpy methods' (the filter's matrix products stay numpy's), so every
    estimate and the covariance are the readable filter's to the bit. The Chapter 3 cart of Table 3.2:
    the pendulum swung out from θ̇(0) = 15 rad/s, measured on its encoders, 1 s at 1 kHz, with a push;
    a subclass that changes the model runs the readable filter."""
    from labd.assembly import build_observer, rig_model

    path = str(config_dir() / "chapter3-cart.toml")
    cfg = load_config(path, overrides=["sim.exact_states=false"])
    rig, period = rig_model(cfg), 1e-3
    compiled = build_observer(cfg, rig, period)
    reference = build_observer(load_config(path, overrides=["observer.extended.compiled=false"]), rig, period)
    assert isinstance(compiled, ExtendedObserver) and isinstance(reference, ExtendedObserver)
    assert compiled._predict is not None and reference._predict is None and not compiled.compiled
    steps = [1.0 / s.counts_per_unit for s in rig.sensor_scales(cfg.rig.encoders)]
    for k in range(1000):
        t = k * period
        x, th = 0.2 * (1.0 - math.cos(0.35 * t)), 0.88 * math.sin(17.0 * t)
        y = [d * math.floor(v / d) for v, d in zip((x, th), steps, strict=True)]
        u = [5.0 * math.sin(3.0 * t) + (40.0 if 300 <= k < 320 else 0.0)]
        fast, slow = compiled.step(y, u), reference.step(y, u)
        assert fast == slow, k
    assert compiled.covariance.tobytes() == reference.covariance.tobytes()

    class Heavier(type(rig)):  # type: ignore[misc]
        def accelerations(self, q: np.ndarray, dq: np.ndarray, force: np.ndarray) -> np.ndarray:
            return 0.5 * super().accelerations(q, dq, force)

    other = Heavier(cfg.rig.plant)
    assert ExtendedObserver(other, period, [1.0, 1.0], [1e-4, 1e-3])._predict is None


def test_observer_kind_is_chosen_in_the_config_and_bad_settings_name_the_key() -> None:
    from labd.assembly import build_pipeline

    path = config_dir() / "ball-beam.toml"
    assert isinstance(build_pipeline(load_config(path)).observer, ExtendedObserver)  # the shipped one
    for kind, cls in (("scheduled", ScheduledObserver), ("luenberger", LinearObserver)):
        pipe = build_pipeline(load_config(path, overrides=[f'observer.kind="{kind}"']))
        assert type(pipe.observer) is cls
    with pytest.raises(ConfigError, match=r"observer\.kind"):
        load_config(path, overrides=['observer.kind="kalman"'])
    noise = r"observer\.extended\.process_noise: has 3 values; rig ball-beam needs 2"
    with pytest.raises(ConfigError, match=noise):
        build_pipeline(load_config(path, overrides=["observer.extended.process_noise=[1.0, 1.0, 1.0]"]))
    scheduled = 'observer.kind="scheduled"'
    with pytest.raises(ConfigError, match=r"scheduled\.grid \[0\.2, 0\.1\] must hold .* increasing"):
        build_pipeline(load_config(path, overrides=[scheduled, "observer.scheduled.grid=[0.2, 0.1]"]))
    with pytest.raises(ConfigError, match=r"no axis 'x'"):
        build_pipeline(load_config(path, overrides=[scheduled, 'observer.scheduled.axis="x"']))
