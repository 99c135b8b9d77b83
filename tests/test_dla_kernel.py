"""The compiled DLA tick (controllers.dla_kernel) against the readable reference (controllers.dla).

Every class of specified axes the thesis has (Chapter 2): unactuated (the ball and beam, θ_d at
acceleration and at velocity level), all axes (the wheel's scheme 1, m = 2) and the wheel's scheme 2,
Euler and RK4, the band guard and the thesis variant's faults. The reference is the same law with
``compiled=False``: the numpy methods of the rig and the law, which the physics tests hold
(tests/test_dla_generic.py). The two are fed the same state each tick and must agree to 1e-12 of each
quantity's scale; the compiled law run twice must agree bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from controllers import dla_kernel
from controllers.dla import DlaLaw, DlaStep
from controllers.kernel_build import bind
from controllers.model_kernels import kernels_for
from labd.core.errors import ControllerFault
from rigs.ball_beam import BallBeamRig
from rigs.rolling_wheel import FigureEightPath, RollingWheelPlant, RollingWheelRig

BB_KDF = [[5.0, -25.0], [-25.0, 606.0]]  # Table 3.3, order (θ, r)
WHEEL_KDF = [[20.0, -1.0, -3.0], [-1.0, 20.0, 1.0], [-3.0, 1.0, 2.0]]  # Table 4.1
PATH = FigureEightPath(duration_s=14.0)
FIELDS = ("command", "kd", "q_d", "dq_d", "ddq_d", "s", "u1", "u2", "f1", "f2", "f1m", "cbar", "kv")
SCALARS = ("c1", "c2", "c3", "delta", "bound", "pivot_ratio")


class BallBeamVelocityRig(BallBeamRig):
    """θ_d at velocity level: the backward difference with M[L, U] ≠ 0."""

    desired_mode = "velocity"


def ball_beam(compiled: bool, **kw: object) -> DlaLaw:
    args: dict = {"kdf": BB_KDF, "lam": [0.05, 2.0], "gamma": 0.0, "alpha1": 1.0, "beta": -1000.0}
    return DlaLaw(BallBeamRig(), compiled=compiled, **(args | {"bound_theta": 0.991} | kw))


def ball_beam_velocity(compiled: bool, **kw: object) -> DlaLaw:
    args: dict = {"kdf": BB_KDF, "lam": [0.05, 2.0], "gamma": 0.5, "alpha1": 1.0, "beta": -1000.0}
    return DlaLaw(BallBeamVelocityRig(), compiled=compiled, **(args | kw))


def wheel(scheme: str) -> Callable[..., DlaLaw]:
    def make(compiled: bool, **kw: object) -> DlaLaw:
        plant = RollingWheelPlant(theta_desired="law" if scheme == "law" else "inverse-dynamics")
        args: dict = {"kdf": WHEEL_KDF, "lam": [1.0, 1.0, 10.0], "gamma": 0.75, "alpha1": 1.0, "beta": -100.0}
        return DlaLaw(RollingWheelRig(plant), compiled=compiled, **(args | kw))

    return make


LAWS: dict[str, tuple[Callable[..., DlaLaw], dict]] = {
    "ball-beam": (ball_beam, {}),
    "ball-beam RK4": (ball_beam, {"integrator": "rk4"}),
    "ball-beam θ_d at velocity level": (ball_beam_velocity, {}),
    "wheel scheme 1 (m = 2, all specified)": (wheel("inverse-dynamics"), {}),
    "wheel scheme 2": (wheel("law"), {}),
    "wheel scheme 2 RK4": (wheel("law"), {"integrator": "rk4"}),
}


def _inputs(law: DlaLaw, k: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """A state near the rig's operating region and its specified axes' desired values at tick k."""
    t = 0.5 + 0.01 * k
    if law.n == 3:
        q_d, dq_d, ddq_d = PATH.sample(t)
        spec = list(law.spec)
        q = q_d + rng.normal(0, 0.02, 3)
        dq = dq_d + rng.normal(0, 0.1, 3)
        return q, dq, q_d[spec], dq_d[spec], ddq_d[spec]
    r_d = 0.1 + 0.1 * (1 - np.cos(0.3 * t))
    q = np.array([rng.normal(0, 0.003), r_d + rng.normal(0, 0.003)])
    dq = rng.normal(0, 0.01, 2)
    return q, dq, np.array([r_d]), np.array([0.03 * np.sin(0.3 * t)]), np.array([0.009 * np.cos(0.3 * t)])


def _close(a: object, b: object, scale: float) -> float:
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(x - y))) / scale if x.size else 0.0


def _kd_dot_scale(law: DlaLaw, ref: DlaStep, q: np.ndarray, dq: np.ndarray) -> float:
    """(2.20)'s terms' size: K̇_D is a difference of P(C − C̄_D) and β(K_D − K_Df), each far larger."""
    p = ref.kd @ np.linalg.inv(law.rig.mass_matrix(q) / law.b)
    pcm = p @ (law.rig.coriolis_matrix(q, dq) / law.b - ref.cbar)
    return max(1.0, float(np.abs(pcm).max()), abs(law.beta) * float(np.abs(ref.kd - law.kdf).max()))


@pytest.mark.parametrize("which", list(LAWS))
def test_compiled_tick_equals_the_reference_to_1e_12(which: str) -> None:
    make, kw = LAWS[which]
    ref, fast = make(False, **kw), make(True, **kw)
    assert fast.compiled and not ref.compiled
    rng = np.random.default_rng(7)
    worst = 0.0
    for k in range(300):
        q, dq, *spec = _inputs(ref, k, rng)
        fast.kd, fast.q_d_u, fast.dq_d_u = ref.kd.copy(), ref.q_d_u.copy(), ref.dq_d_u.copy()
        a = ref.step(q, dq, *spec, 0.001)
        b = fast.step(q, dq, *spec, 0.001)
        for name in FIELDS:
            scale = max(1.0, float(np.abs(getattr(a, name)).max()) if np.size(getattr(a, name)) else 1.0)
            worst = max(worst, _close(getattr(a, name), getattr(b, name), scale))
        for name in SCALARS:
            worst = max(worst, _close(getattr(a, name), getattr(b, name), max(1.0, abs(getattr(a, name)))))
        worst = max(worst, _close(a.kd_dot, b.kd_dot, _kd_dot_scale(ref, a, q, dq)))
        assert abs(a.residual - b.residual) <= 1e-12 * max(1.0, a.residual)
        # the state each carries into the next tick
        for x, y in ((ref.kd, fast.kd), (ref.q_d_u, fast.q_d_u), (ref.dq_d_u, fast.dq_d_u)):
            worst = max(worst, _close(x, y, max(1.0, float(np.abs(x).max()) if x.size else 1.0)))
    assert worst <= 1e-12, f"{which}: largest relative difference {worst:.3g}"


@pytest.mark.parametrize("which", list(LAWS))
def test_compiled_law_is_bit_identical_from_run_to_run(which: str) -> None:
    make, kw = LAWS[which]
    runs = []
    for _ in range(2):
        law = make(True, **kw)
        rng = np.random.default_rng(3)
        rows = []
        for k in range(200):
            q, dq, *spec = _inputs(law, k, rng)
            command, block, residual = law.compiled_tick(q, dq, *spec, 0.001)
            rows.append(np.concatenate([command, block, [residual], law.kd.ravel()]))
        runs.append(np.array(rows))
    assert runs[0].tobytes() == runs[1].tobytes()


PACKED = ("ball-beam", "wheel scheme 1 (m = 2, all specified)", "wheel scheme 2 RK4")


@pytest.mark.parametrize("which", PACKED)
def test_the_tick_from_the_loops_floats_is_the_array_tick_bit_for_bit(which: str) -> None:
    """The loop hands the law plain floats, packed into one array (compiled_tick_values): the same
    kernel on the same values as the five-array tick, so the same bits, state carried over included."""
    make, kw = LAWS[which]
    arrays, packed = make(True, **kw), make(True, **kw)
    rng = np.random.default_rng(5)
    for k in range(200):
        q, dq, *spec = _inputs(arrays, k, rng)
        a = arrays.compiled_tick(q, dq, *spec, 0.001)
        b = packed.compiled_tick_values(q.tolist(), dq.tolist(), *(list(v) for v in spec), 0.001)
        assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes() and a[2] == b[2]
        assert arrays.kd.tobytes() == packed.kd.tobytes()
        assert arrays.q_d_u.tobytes() == packed.q_d_u.tobytes()


def test_the_loops_tick_faults_as_the_reference_and_keeps_its_state() -> None:
    """A fault on the loop's tick (the packed kernel) raises the reference's message and leaves K_D
    and the desired history as they were."""
    law = ball_beam(True, singularity_margin=1.5)  # a ratio ≤ 1 is always below it
    before = (law.kd.copy(), law.q_d_u.copy(), law.dq_d_u.copy())
    with pytest.raises(ControllerFault, match=r"near the \(2.19\) singularity: pivot ratio"):
        law.compiled_tick_values([0.0, 0.1], [0.0, 0.0], [0.1], [0.0], [0.0], 0.001)
    after = (law.kd, law.q_d_u, law.dq_d_u)
    assert all(a.tobytes() == b.tobytes() for a, b in zip(before, after, strict=True))


def test_compiled_faults_say_what_the_reference_says() -> None:
    """The (2.19) singularity and the thesis variant leaving the band fault with the reference's text."""
    for compiled in (False, True):
        law = ball_beam(compiled, singularity_margin=1.5)  # a ratio ≤ 1 is always below it
        with pytest.raises(ControllerFault, match=r"near the \(2.19\) singularity: pivot ratio"):
            law.step(np.array([0.0, 0.1]), np.zeros(2), [0.1], [0.0], [0.0], 0.001)
    messages = []
    for compiled in (False, True):
        law = ball_beam(compiled, variant="thesis", kd_band_ratio=1.0001)
        law.kd = law.kdf * 1.01  # its next step leaves the narrow band
        with pytest.raises(ControllerFault, match="left the eigenvalue band") as err:
            law.step(np.array([0.0, 0.1]), np.zeros(2), [0.1], [0.0], [0.0], 0.001)
        messages.append(str(err.value).split(":")[0])
    assert messages[0] == messages[1]


def test_a_subclass_that_changes_the_model_runs_the_reference() -> None:
    """Kernels stand for the class that wrote them: an overridden u₂ is not silently replaced."""

    class OtherU2(BallBeamRig):
        def u2(self, *args: object) -> np.ndarray:  # type: ignore[override]
            return np.zeros(1)

    assert kernels_for(OtherU2()) is None
    assert kernels_for(BallBeamVelocityRig()) is not None  # same model, another desired mode
    assert kernels_for(RollingWheelRig(RollingWheelPlant(theta_desired="law"))) is not None


def test_generated_kernels_live_in_the_kernel_folder_with_the_rigs_functions_bound(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The generated copy is written where LABD_KERNEL_DIR says (never the source tree), once."""
    monkeypatch.setenv("LABD_KERNEL_DIR", str(tmp_path))
    k = BallBeamRig().model_kernels()
    functions = {"mass": k.mass, "coriolis": k.coriolis, "gravity": k.gravity, "u2_fn": k.u2}
    mod = bind(dla_kernel, functions)
    assert Path(str(mod.__file__)).parent == tmp_path
    assert (mod.mass, mod.coriolis, mod.gravity, mod.u2_fn) == (k.mass, k.coriolis, k.gravity, k.u2)
    assert dla_kernel.mass is None  # the template itself is untouched
    assert bind(dla_kernel, functions) is mod
    assert [p.name for p in tmp_path.glob("*.py")] == [Path(str(mod.__file__)).name]
