"""The DLA's linearised closed loop, its constant search, the named sets and the integral action."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from pinned import THESIS

from controllers.config import DlaParams
from controllers.linear_tuning import discretised_plant, linearise, search
from controllers.tuning_config import TuneLinearConfig
from labd.assembly import build_pipeline, rig_model, schema_for
from labd.config import load_config
from labd.core.errors import ConfigError
from rigs.cart.dla import CartDla

T = 1.0 / 400.0
SHORT_SEARCH = {
    "iterations": 4, "population": 5, "seed": 2, "min_damping": 0.2, "lambda_range_per_s": [0.5, 3.0],
    "gamma_range_per_s": [0.0, 2.0], "alpha1_range": [0.0, 2.0], "kdf_factor": 3.0,
}  # fmt: skip


@pytest.fixture(scope="module")
def lab() -> tuple[object, object]:
    cfg = load_config(overrides=THESIS)
    return cfg, rig_model(cfg)


def test_thesis_constants_linearise_to_the_issue_s_slow_poles(lab: tuple[object, object]) -> None:
    cfg, rig = lab
    loop = linearise(rig, cfg.controller.dla, T)  # type: ignore[attr-defined]
    poles = loop.poles_per_s
    assert loop.slowest.real == pytest.approx(-0.51, abs=0.01) and abs(loop.slowest.imag) == pytest.approx(
        2.26, abs=0.01
    )
    assert np.min(np.abs(poles - (-0.59))) < 0.01  # the real pole near −0.59
    assert loop.stable and loop.min_damping == pytest.approx(0.219, abs=0.005)


def test_the_gains_are_the_fast_cart_law_s_own_derivatives(lab: tuple[object, object]) -> None:
    """∂u/∂(x, θ, ẋ, θ̇) from the generic law equal central differences of the closed-form CartDla."""
    cfg, rig = lab
    loop = linearise(rig, cfg.controller.dla, T)  # type: ignore[attr-defined]
    law = CartDla(rig.params, cfg.controller.dla)  # type: ignore[attr-defined]
    record = [0.0] * 64
    h = 1e-6
    for j in range(4):
        state = [0.0] * 4
        state[j] = h
        law.reset()
        up = law.command(*state, 0.0, 0.0, 0.0, T, record)
        state[j] = -h
        law.reset()
        um = law.command(*state, 0.0, 0.0, 0.0, T, record)
        assert loop.gains[0, j] == pytest.approx((up - um) / (2 * h), rel=1e-5)


def test_the_linearisation_predicts_the_simulated_response(lab: tuple[object, object]) -> None:
    """From 5 cm off, exact states, no friction: the simulator's cart follows the linearised tick map."""
    from labd.simulate import simulate

    cfg, rig = lab
    loop = linearise(rig, cfg.controller.dla, T)  # type: ignore[attr-defined]
    res = simulate(
        cfg,  # type: ignore[arg-type]
        duration_s=5.0,
        exact_states=True,
        initial_state=[0.05, 0.0, 0.0, 0.0],
        overrides=["sim.friction.enabled=false", "antistiction.enabled=false", "trajectory.amplitude_m=0.0"],
    )
    z = np.zeros(len(loop.states))
    z[0] = 0.05
    predicted = []
    for _ in range(len(res.t_s)):
        predicted.append(z[0])
        z = loop.matrix @ z
    error = np.abs(res.true_state[:, 0] - np.asarray(predicted))
    assert np.max(error) < 0.05 * 0.05, np.max(error)  # within 5 % of the offset, over 5 s
    assert abs(res.true_state[-1, 0]) < 0.2 * 0.05  # and it did decay


def test_a_short_search_moves_the_slowest_pole_left_within_the_constraints(
    lab: tuple[object, object], tmp_path: Path
) -> None:
    cfg, rig = lab
    # a short search in a narrow box around Table 5.2, the thesis's ζ = 0.22 as the floor
    tl = TuneLinearConfig(**SHORT_SEARCH)
    res = search(rig, cfg.controller.dla, T, tl)  # type: ignore[attr-defined]
    assert res.feasible and res.best.slowest.real < res.start.slowest.real - 0.5  # −0.51 → −1.37 1/s
    assert res.best.min_damping >= tl.min_damping - 1e-9
    assert np.all(np.max(np.abs(res.best.gains), axis=0) <= np.asarray(tl.max_gains))
    assert res.constants.beta == cfg.controller.dla.beta  # type: ignore[attr-defined]
    # the result's own linearisation, from a fresh start, is what the search reported
    again = linearise(rig, res.constants, T, discretised_plant(rig, T))
    assert np.allclose(again.poles_per_s, res.best.poles_per_s)


def test_tune_linear_writes_a_set_that_a_config_selects(tmp_path: Path) -> None:
    box = [f"--set=tune_linear.{k}={v}" for k, v in SHORT_SEARCH.items() if k not in ("iterations", "seed")]
    out = subprocess.run(
        [sys.executable, "-m", "labd.cli", "tune-linear", "--search", "--iterations", "4", "--seed", "2",
         *box, "--set", "controller.dla.constants=thesis", "--params-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "-0.5077 ± 2.257j" in out.stdout and "∂u/∂theta" in out.stdout
    path = tmp_path / "dla-v001.toml"
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    assert data["set"]["kind"] == "dla" and data["set"]["labd_version"]
    prov, fit = data["provenance"], data["fit"]
    assert prov["rig"] == "lab-cart" and prov["rate_hz"] == 400.0 and prov["date_utc"]
    assert fit["min_damping"] == 0.2 and fit["searched"] == ["lambda", "kdf", "gamma", "alpha1"]
    assert min(fit["damping"]) >= 0.2 and fit["slowest_re_per_s"] < fit["start_slowest_re_per_s"] - 0.5
    assert fit["pivot_ratio"] >= 0.05
    cfg = load_config(overrides=[f"params.dir={str(tmp_path)!r}", "controller.dla.constants=dla-v001"])
    assert cfg.controller.dla.lambda_ == data["dla"]["lambda"] and cfg.controller.dla.beta == -100.0
    assert cfg.controller.dla.constants_applied == "dla-v001"


def test_the_shipped_default_is_a_tuned_set_with_integral_action_and_the_thesis_stays() -> None:
    shipped = load_config()
    dla = shipped.controller.dla
    assert dla.constants_applied and dla.constants_applied != "thesis" and dla.integral_gain_per_s > 0
    thesis = load_config(overrides=THESIS).controller.dla
    table = DlaParams()
    assert (thesis.lambda_, thesis.kdf, thesis.gamma, thesis.alpha1, thesis.beta) == (
        table.lambda_, table.kdf, table.gamma, table.alpha1, table.beta
    )  # fmt: skip
    assert thesis.integral_gain_per_s == 0.0
    loop = linearise(rig_model(shipped), dla, T)
    tl = shipped.tune_linear
    assert loop.min_damping >= tl.min_damping and loop.slowest.real < -0.51
    assert dla.beta == thesis.beta
    # an explicit key wins over the set
    assert load_config(overrides=["controller.dla.gamma=0.7"]).controller.dla.gamma == 0.7


def test_unstable_constants_are_refused_naming_the_eigenvalue() -> None:
    # integral action on the thesis constants diverges: k_I = 1/s puts a pair at +0.32 ± 2.48j
    with pytest.raises(ConfigError, match=r"unstable: eigenvalue 0\.32\d* ± 2\.47\d*j 1/s \(Re > 0\)"):
        load_config(overrides=[*THESIS, "controller.dla.integral_gain_per_s=1.0"])
    with pytest.raises(ConfigError, match=r"controller\.dla\.constants: 'nope' is no set"):
        load_config(overrides=["controller.dla.constants=nope"])
    out = subprocess.run(
        [sys.executable, "-m", "labd.cli", "config", "show", "--set", "controller.dla.constants=thesis",
         "--set", "controller.dla.integral_gain_per_s=1.0"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert out.returncode != 0 and "Traceback" not in out.stderr
    assert "eigenvalue" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_integral_off_is_today_s_law_bit_for_bit() -> None:
    """The thesis set with the integral gain 0 builds the law without the option (no wrapper, no
    extra field), and its records equal those of a config that writes the thesis constants itself."""
    from test_controllers_pipeline import _run

    cfg = load_config(overrides=THESIS)
    pipe = build_pipeline(cfg)
    assert isinstance(pipe.law, CartDla) and "x_integral_ms" not in schema_for(cfg).control_fields
    t = DlaParams()
    written = load_config(
        overrides=[
            "controller.dla.constants=''", f"controller.dla.lambda={t.lambda_}",
            f"controller.dla.kdf={t.kdf}", f"controller.dla.gamma={t.gamma}",
            f"controller.dla.alpha1={t.alpha1}", "controller.dla.integral_gain_per_s=0.0",
            "observer.kind=luenberger", "antistiction.standstill_knee_v=0.0",
        ]
    )  # fmt: skip
    assert _run(pipe, 400) == _run(build_pipeline(written), 400)


def test_integral_action_shifts_the_reference_holds_while_saturated_and_clamps() -> None:
    from controllers.integral import IntegralAction

    cfg = load_config(overrides=["controller.dla.integral_rest_fraction=1.0"])
    pipe = build_pipeline(cfg)
    law = pipe.law
    assert isinstance(law, IntegralAction) and isinstance(law.law, CartDla)
    names = schema_for(cfg).control_fields
    slot = names.index("x_integral_ms")
    rec = [0.0] * len(names)
    law.reset()
    for _ in range(10):  # a steady 1 mm error integrates at 1 mm per second
        law.update([0.001, 0.0], [0.0, 0.0], ([0.0], [0.0], [0.0]), T, rec)
    assert law.z[0] == pytest.approx(10 * T * 0.001) and rec[slot] == pytest.approx(9 * T * 0.001)
    assert rec[names.index("x_d_m")] == 0.0  # the log keeps the true reference
    before = law.z[0]
    law.held = True  # the last command saturated: no integration this tick
    law.update([0.001, 0.0], [0.0, 0.0], ([0.0], [0.0], [0.0]), T, rec)
    assert law.z[0] == before
    law.set_state([0.999 * law.z_max])  # a big error takes z_I to the clamp, and it stays there
    for _ in range(3):
        law.held = False
        law.update([0.5, 0.0], [0.0, 0.0], ([0.0], [0.0], [0.0]), T, rec)
    assert law.k_i * law.z[0] == pytest.approx(cfg.controller.dla.integral_clamp_m)


def test_while_the_reference_stands_still_the_integral_runs_at_its_rest_fraction() -> None:
    cfg = load_config()
    frac = cfg.controller.dla.integral_rest_fraction
    assert 0.0 < frac < 1.0  # the shipped lab cart integrates slower at rest
    law = build_pipeline(cfg).law
    rec = [0.0] * len(schema_for(cfg).control_fields)
    for reference, rate in ((([0.0], [0.0], [0.0]), frac), (([0.0], [0.01], [0.0]), 1.0)):
        law.reset()
        for _ in range(10):  # a steady 1 mm error
            law.update([0.001, 0.0], [0.0, 0.0], reference, T, rec)
        assert law.z[0] == pytest.approx(10 * T * 0.001 * rate, rel=1e-12)
    law.reset()  # accelerating from rest (the cosine's first tick) counts as moving
    law.update([0.001, 0.0], [0.0, 0.0], ([0.0], [0.0], [0.1]), T, rec)
    assert law.z[0] == pytest.approx(T * 0.001, rel=1e-12)
    # the linearisation is of the loop as it tracks: the same with the rest fraction or without
    rig = rig_model(cfg)
    full = load_config(overrides=["controller.dla.integral_rest_fraction=1.0"])
    a, b = (linearise(rig, c.controller.dla, T).poles_per_s for c in (cfg, full))
    assert np.allclose(a, b, rtol=0, atol=1e-9)


def _rest(items: list[str], offset: tuple[float, float], duration_s: float = 60.0) -> tuple[float, float]:
    """(half peak-to-peak of x, mean of x − x_d) over the second half of a run at an encoder offset."""
    from labd.simulate import simulate

    grid = [
        f"sim.encoders.cart_offset_counts={offset[0]!r}",
        f"sim.encoders.pendulum_offset_counts={offset[1]!r}",
    ]
    res = simulate(load_config(overrides=[*items, *grid]), duration_s=duration_s)
    assert not res.diverged, res.fault
    half = len(res.x_m) // 2
    x = res.x_m[half:]
    return 0.5 * float(np.max(x) - np.min(x)), float(np.mean(res.tracking_error_m[half:]))


# x_d = 0 from 5 mm and 10 mrad off, as bench.tracking's "rest" row; its worst offsets (k/7, 2k/7 mod 1)
REST = [
    "trajectory.amplitude_m=0.0",
    "sim.initial.cart_position_m=0.005",
    "sim.initial.pendulum_angle_rad=0.01",
]
HUNTING = ["controller.dla.integral_rest_fraction=1.0", "antistiction.standstill_knee_v=0.0"]


@pytest.mark.slow
@pytest.mark.parametrize("k", [3, 4])
def test_the_shipped_default_rests_within_2_mm_where_integrating_at_full_rate_hunts(k: int) -> None:
    """docs/tuning.md: a resting limit cycle ≤ 2 mm half peak-to-peak (friction on, encoders quantising).
    With the integral at full rate at rest and no breakaway at standstill the same cart hunts wider."""
    offset = (k / 7, (2 * k % 7) / 7)
    shipped, _ = _rest(REST, offset)
    hunting, _ = _rest([*REST, *HUNTING], offset)
    assert shipped <= 2.0e-3, shipped
    assert hunting > 2.0e-3 and hunting > 1.2 * shipped, (hunting, shipped)


@pytest.mark.slow
def test_after_a_move_the_cart_rests_on_its_target() -> None:
    """A 0.1 m step, then x_d stands still: the limit cycle stays ≤ 2 mm and the integral, slower at
    rest but still on, works off the offset the move left (held still it would keep ≈ 10 mm)."""
    move = ["trajectory.kind=smooth_step", "trajectory.start_m=0.0", "trajectory.target_m=0.1"]
    for k in (1, 4):
        half_pp, offset = _rest(move, (k / 7, (2 * k % 7) / 7), duration_s=40.0)
        assert half_pp <= 2.0e-3 and abs(offset) <= 0.5e-3, (k, half_pp, offset)


@pytest.mark.slow
def test_the_shipped_default_beats_the_thesis_constants_on_the_bench() -> None:
    """bench.tracking's rows, short: 3 encoder offsets × 20 s, friction on, observer in the loop."""
    from labd.simulate import simulate

    def rms(items: list[str]) -> tuple[list[float], float]:
        out, peak = [], 0.0
        for k in range(3):
            grid = [
                f"sim.encoders.cart_offset_counts={k / 3!r}",
                f"sim.encoders.pendulum_offset_counts={2 * k % 3 / 3!r}",
            ]
            res = simulate(load_config(overrides=[*items, *grid]), duration_s=20.0)
            assert not res.diverged, res.fault
            out.append(res.summary["rms_error_m"])
            peak = max(peak, res.summary["max_abs_volts"])
        return out, peak

    shipped, peak = rms([])
    thesis, _ = rms(THESIS)
    assert max(shipped) <= 1.5e-3, shipped
    assert float(np.median(shipped)) < 0.5 * float(np.median(thesis)), (shipped, thesis)
    assert peak < 10.0  # within the DAQ's range: the tuned gains and d̂ do not saturate the command


def test_a_run_with_integral_action_logs_z_i_and_reruns_bit_exactly(tmp_path: Path) -> None:
    from labd.loopproc import run_in_process
    from labd.replay import rerun
    from labd.runs import RunSpec
    from logs.reader import open_log

    cfg = load_config(overrides=["sim.encoders.cart_offset_counts=0.5"])
    run_in_process(cfg, RunSpec(duration_s=1.0, realtime=False, out=tmp_path / "i.mcap"))
    log = open_log(tmp_path / "i.mcap")
    z = log.ticks()["x_integral_ms"]
    assert np.max(np.abs(z)) > 0.0 and np.all(np.abs(z) * cfg.controller.dla.integral_gain_per_s <= 0.01)
    res = rerun(log)
    assert res.exact and res.field_max_abs_diff["x_integral_ms"] == 0.0
    changed = rerun(log, ["controller.dla.integral_gain_per_s=0.5"])
    assert not changed.exact  # the rerun does recompute the integral
