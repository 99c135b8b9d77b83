"""Step tests and friction tests on the simulator, through the normal loop and the MCAP log, against a
true plant unlike the config (encoder quantisation, 12-bit DAC, Karnopp/Stribeck friction on)."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from labd.cli import main
from labd.config import LabConfig, load_config
from labd.core.errors import FitError
from logs.reader import open_log
from sysid.data import OnBlocksData
from sysid.design import FrictionTestDesign, StepTestDesign
from sysid.fit import fit_steps
from sysid.friction import fit_friction
from sysid.onblocks import DriveParams, simulate_on_blocks
from sysid.simdata import acquire_direct

TRUE_A2_KG = 2.35  # configs/lab-cart.toml: 2.8188
TRUE_A3_NS_PER_M = 7.3  # 6.4777
TRUE_COULOMB_POS_N = 2.2  # 2.5
TRUE_COULOMB_NEG_N = 2.7  # 3.0
TRUE_STATIC_POS_N = 3.6  # 4.0
TRUE_STATIC_NEG_N = 4.1  # 4.5


def true_overrides(tmp: Path) -> list[str]:
    return [
        f"sim.plant.a2_kg={TRUE_A2_KG}",
        f"sim.plant.a3_ns_per_m={TRUE_A3_NS_PER_M}",
        f"sim.friction.coulomb_pos_n={TRUE_COULOMB_POS_N}",
        f"sim.friction.coulomb_neg_n={TRUE_COULOMB_NEG_N}",
        f"sim.friction.static_pos_n={TRUE_STATIC_POS_N}",
        f"sim.friction.static_neg_n={TRUE_STATIC_NEG_N}",
        "sim.friction.enabled=true",
        "sim.encoders.cart_offset_counts=0.3",  # the quantisation grid is not centred on the start
        f'params.dir="{tmp / "params"}"',
    ]


def true_config(tmp: Path, *extra: str) -> LabConfig:
    return load_config(None, [*true_overrides(tmp), f'log.dir="{tmp / "runs"}"', *extra])


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def set_args(tmp: Path) -> list[str]:
    return [a for o in true_overrides(tmp) for a in ("--set", o)]


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sysid")


@pytest.fixture(scope="module")
def step_cli(work: Path) -> dict[str, object]:
    """`labd sysid step --json` once: the default series (±1, ±2, ±3, ±4 V) through the rig's loop process."""
    code, out, err = run_cli(["sysid", "step", *set_args(work), "--out", str(work / "runs"), "--json"])
    assert code == 0, err
    return json.loads(out)


def test_the_step_cli_prints_one_json_object_with_the_issue_keys(step_cli: dict[str, object]) -> None:
    for key in ("A2", "A3", "A4", "coulomb_pos_n", "coulomb_neg_n", "thesis_A2", "thesis_A3", "intervals"):
        assert key in step_cli
    assert step_cli["A4"] == pytest.approx(4.9695)  # from the config, not fitted
    assert "config" in str(step_cli["A4_source"])
    intervals = step_cli["intervals"]
    assert isinstance(intervals, dict)
    assert set(intervals) == {"a2_kg", "a3_ns_per_m", "coulomb_pos_n", "coulomb_neg_n"}
    assert Path(str(step_cli["parameter_set"])).is_file()
    plots = [Path(p) for p in step_cli["plots"]]  # type: ignore[attr-defined]
    assert len(plots) == 8 and all(p.stat().st_size > 10_000 for p in plots)
    assert Path(str(step_cli["log"])).is_file()


def test_joint_fit_recovers_the_true_drive(step_cli: dict[str, object]) -> None:
    assert step_cli["A2"] == pytest.approx(TRUE_A2_KG, rel=0.02)
    assert step_cli["A3"] == pytest.approx(TRUE_A3_NS_PER_M, rel=0.02)
    assert step_cli["coulomb_pos_n"] == pytest.approx(TRUE_COULOMB_POS_N, rel=0.10)
    assert step_cli["coulomb_neg_n"] == pytest.approx(TRUE_COULOMB_NEG_N, rel=0.10)
    intervals = step_cli["intervals"]
    assert isinstance(intervals, dict)
    for key, truth in (("a2_kg", TRUE_A2_KG), ("a3_ns_per_m", TRUE_A3_NS_PER_M)):
        lo, hi = intervals[key]
        assert lo < truth < hi, (key, lo, hi)  # the 95 % interval (autocorrelation-inflated) holds the truth
        assert (hi - lo) / truth < 0.02  # and is informative


def test_thesis_method_is_biased_high_by_coulomb_friction_as_predicted(step_cli: dict[str, object]) -> None:
    # Coulomb friction lowers the steady velocity to (A4·V − F_c)/A3, so A3 = A4·V/ẋ_ss comes out
    # high by A4·V/(A4·V − F_c): most at the smallest step, and on average well above the truth.
    a4 = float(step_cli["A4"])  # type: ignore[arg-type]
    assert float(step_cli["thesis_A3"]) > 1.1 * TRUE_A3_NS_PER_M  # type: ignore[arg-type]
    assert float(step_cli["thesis_A2"]) > 1.1 * TRUE_A2_KG  # type: ignore[arg-type]
    for step in step_cli["steps"]:  # type: ignore[attr-defined]
        force = a4 * abs(step["volts"])
        coulomb = TRUE_COULOMB_POS_N if step["volts"] > 0 else TRUE_COULOMB_NEG_N
        predicted = TRUE_A3_NS_PER_M * force / (force - coulomb)
        assert step["thesis_A3"] > TRUE_A3_NS_PER_M
        assert step["thesis_A3"] == pytest.approx(predicted, rel=0.02)
        # (5.28) fits the time constant A2/A3 of the sliding motion, so A2 inherits the same factor
        assert step["thesis_A2"] / step["thesis_A3"] == pytest.approx(TRUE_A2_KG / TRUE_A3_NS_PER_M, rel=0.05)


def test_the_log_is_an_ordinary_run_log_and_refits_the_same(step_cli: dict[str, object], work: Path) -> None:
    log = open_log(str(step_cli["log"]))
    assert log.run_metadata["kind"] == "sysid_step"
    assert json.loads(log.run_metadata["on_blocks"]) is True
    assert log.config["sim"]["plant"]["a2_kg"] == TRUE_A2_KG
    code, out, err = run_cli(
        ["sysid", "fit", str(step_cli["log"]), *set_args(work), "--no-write", "--no-plots", "--json"]
    )
    assert code == 0, err
    refit = json.loads(out)
    assert refit["A2"] == pytest.approx(step_cli["A2"], rel=1e-9)
    assert refit["parameter_set"] is None


def test_the_parameter_set_has_its_provenance(step_cli: dict[str, object]) -> None:
    import tomllib

    data = tomllib.loads(Path(str(step_cli["parameter_set"])).read_text())
    assert data["set"]["kind"] == "drive" and data["set"]["labd_version"]
    assert data["plant"]["a2_kg"] == pytest.approx(step_cli["A2"])
    assert data["friction"]["coulomb_neg_n"] == pytest.approx(step_cli["coulomb_neg_n"])
    prov = data["provenance"]
    assert prov["logs"] == [step_cli["log"]] and prov["runs"] == [step_cli["run_id"]]
    assert prov["config"]["sim"]["plant"]["a3_ns_per_m"] == TRUE_A3_NS_PER_M
    assert (
        data["fit"]["intervals"]["a2_kg"][0] < data["plant"]["a2_kg"] < data["fit"]["intervals"]["a2_kg"][1]
    )
    assert data["fit"]["residual_rms_m"] > 0 and len(data["fit"]["steps"]) == 8


def test_friction_test_recovers_breakaway_and_sliding_levels(work: Path) -> None:
    code, out, err = run_cli(
        ["sysid", "friction", *set_args(work), "--out", str(work / "friction"), "--json", "--no-plots"]
    )
    assert code == 0, err
    result = json.loads(out)
    assert result["static_pos_n"] == pytest.approx(TRUE_STATIC_POS_N, rel=0.10)
    assert result["static_neg_n"] == pytest.approx(TRUE_STATIC_NEG_N, rel=0.10)
    assert result["coulomb_pos_n"] == pytest.approx(TRUE_COULOMB_POS_N, rel=0.10)
    assert result["coulomb_neg_n"] == pytest.approx(TRUE_COULOMB_NEG_N, rel=0.10)
    # the set it writes is one the antistiction section takes
    cfg = load_config(None, [*true_overrides(work), f"params.rig={Path(result['parameter_set']).stem}"])
    assert cfg.antistiction.static_neg_n == pytest.approx(result["static_neg_n"])
    assert cfg.antistiction.coulomb_pos_n == pytest.approx(result["coulomb_pos_n"])
    assert "parameter set friction-v" in cfg.antistiction.source


# --- errors that name the step ------------------------------------------------------------------------


def test_a_step_too_short_for_steady_state_is_named(work: Path) -> None:
    cfg = true_config(work)
    data = acquire_direct(cfg, StepTestDesign((2.0,), "forward", duration_each_s=0.5, rest_s=1.5))
    with pytest.raises(FitError, match=r"step 1 \(\+2 V.*did not reach steady state.*--duration-each"):
        fit_steps([data])


def test_a_step_below_breakaway_is_named(work: Path) -> None:
    cfg = true_config(work)
    # A4·V = 4.97·0.6 = 2.98 N: above Coulomb (2.2 N) but below breakaway (3.6 N): the cart never moves
    data = acquire_direct(cfg, StepTestDesign((2.0, 0.6), "forward", duration_each_s=3.0, rest_s=2.0))
    with pytest.raises(FitError, match=r"step 2 \(\+0.6 V.*never moved.*breakaway"):
        fit_steps([data])


def test_a_saturated_amplifier_is_named(work: Path) -> None:
    cfg = true_config(work, "sim.amplifier.max_output_v=7.5")  # 3 V × gain 3 = 9 V at the motor
    data = acquire_direct(cfg, StepTestDesign((1.0, 3.0), "forward", duration_each_s=3.0, rest_s=2.0))
    with pytest.raises(FitError, match=r"step 2 \(\+3 V.*amplifier saturated"):
        fit_steps([data])


def test_a_log_that_is_not_a_step_test_is_refused(work: Path, tmp_path: Path) -> None:
    cfg = true_config(work)
    ramps = acquire_direct(cfg, FrictionTestDesign(peak_volts=1.5, ramp_s=2.0))
    with pytest.raises(FitError, match=r"friction_ramp.*is not a step test"):
        fit_steps([ramps])
    ramps_as_steps = OnBlocksData(**{**ramps.__dict__, "kind": ""})
    with pytest.raises(FitError, match=r"ramp, not a step test"):
        fit_steps([ramps_as_steps])
    junk = tmp_path / "notes.mcap"
    junk.write_text("not a log")
    code, _, err = run_cli(["sysid", "fit", str(junk), "--set", f'params.dir="{tmp_path / "p"}"'])
    assert code == 2 and "no parameter set was written" in err
    assert not (tmp_path / "p").exists()


def test_a_failed_fit_after_a_run_writes_no_parameter_set(work: Path) -> None:
    params = work / "failed-params"
    code, _, err = run_cli(
        [
            "sysid", "step", *set_args(work), "--set", f'params.dir="{params}"', "--volts", "0.6",
            "--directions", "forward", "--duration-each", "1", "--rest", "0.5", "--out", str(work / "failed"),
        ]
    )  # fmt: skip
    assert code == 2
    assert "never moved" in err and "no parameter set was written" in err and "labd sysid fit" in err
    assert not params.exists() or not list(params.glob("*.toml"))
    assert len(list((work / "failed").glob("*.mcap"))) == 1  # the log is kept


# --- the model the joint fit integrates ---------------------------------------------------------------


def test_the_exact_on_blocks_integrator_matches_an_adaptive_ode_solver() -> None:
    p = DriveParams(2.3, 7.1, 4.9695, 2.4, 3.1)
    t = np.arange(2400) / 400.0  # exact multiples: the command changes exactly on a sample
    segments = [(0.5, 0.0), (3.0, 1.7), (3.8, -2.5), (6.0, 0.0)]  # (end time, volts)
    volts = np.select([t < 0.5, t < 3.0, t < 3.8], [0.0, 1.7, -2.5], 0.0)
    x, v = simulate_on_blocks(t, volts, p)

    # reference: scipy's adaptive RK45, phase by phase, a velocity zero crossing ending a phase
    ref_x = np.full_like(t, np.nan)
    x0, v0, t0 = 0.0, 0.0, 0.0
    for end, u in segments:
        force = p.a4_n_per_v * u
        while t0 < end - 1e-12:
            if v0 != 0.0:
                s = math.copysign(1.0, v0)
            elif force > p.coulomb_pos_n:
                s = 1.0
            elif force < -p.coulomb_neg_n:
                s = -1.0
            else:  # stuck until the command changes
                ref_x[(t >= t0 - 1e-12) & (t < end - 1e-12)] = x0
                t0 = end
                break
            fc = p.coulomb_pos_n if s > 0 else p.coulomb_neg_n

            def rhs(
                _: float, y: np.ndarray, s: float = s, fc: float = fc, force: float = force
            ) -> list[float]:
                return [y[1], (force - p.a3_ns_per_m * y[1] - s * fc) / p.a2_kg]

            def stopped(_: float, y: np.ndarray, s: float = s) -> float:
                return float(s * y[1])

            stopped.terminal = True  # type: ignore[attr-defined]
            stopped.direction = -1  # type: ignore[attr-defined]
            sel = np.flatnonzero((t >= t0 - 1e-12) & (t < end - 1e-12))
            sol = solve_ivp(
                rhs, (t0, end), [x0, v0 if v0 else s * 1e-12], t_eval=np.append(t[sel], end), events=stopped,
                rtol=1e-11, atol=1e-13,
            )  # fmt: skip
            n_in = min(len(sol.t), len(sel))
            ref_x[sel[:n_in]] = sol.y[0][:n_in]
            if sol.status == 1:
                t0, x0, v0 = float(sol.t_events[0][0]), float(sol.y_events[0][0][0]), 0.0
            else:
                t0, x0, v0 = end, float(sol.y[0, -1]), float(sol.y[1, -1])
    # the sample at exactly t = 6.0 s is not in t; everything else must agree
    np.testing.assert_allclose(x, ref_x, atol=1e-7)
    assert math.isclose(v[int(2.9 * 400)], (4.9695 * 1.7 - 2.4) / 7.1, rel_tol=1e-3)


def test_friction_fit_of_direct_data_agrees_with_the_truth(work: Path) -> None:
    cfg = true_config(work)
    fit = fit_friction([acquire_direct(cfg, FrictionTestDesign(peak_volts=1.6, ramp_s=6.0))])
    assert fit.static_pos_n == pytest.approx(TRUE_STATIC_POS_N, rel=0.05)
    assert fit.coulomb_neg_n == pytest.approx(TRUE_COULOMB_NEG_N, rel=0.05)


def test_several_logs_fit_together_and_steps_are_numbered_across_them(work: Path) -> None:
    cfg = true_config(work)
    first = acquire_direct(cfg, StepTestDesign((1.5, 2.5), "both", duration_each_s=3.0, rest_s=2.0))
    second = acquire_direct(cfg, StepTestDesign((3.5,), "both", duration_each_s=3.0, rest_s=2.0))
    result = fit_steps([first, second])
    assert [m.step.number for m in result.measurements] == [1, 2, 3, 4, 5, 6]
    assert [m.step.volts for m in result.measurements][-2:] == [3.5, -3.5]
    assert result.joint.a2_kg == pytest.approx(TRUE_A2_KG, rel=0.02)
    assert result.joint.coulomb_neg_n == pytest.approx(TRUE_COULOMB_NEG_N, rel=0.10)
    # one direction only: the other Coulomb level is not identified and is reported as such
    forward = fit_steps([acquire_direct(cfg, StepTestDesign((1.5, 3.0), "forward", duration_each_s=3.0))])
    assert forward.joint.coulomb_neg_n is None and "coulomb_neg_n" not in forward.joint.ci95
    assert forward.joint.coulomb_pos_n == pytest.approx(TRUE_COULOMB_POS_N, rel=0.10)


def test_encoder_noise_widens_the_checks_but_not_the_answer(work: Path) -> None:
    cfg = true_config(work, "sim.encoders.noise_counts_std=0.7", "sim.encoders.seed=3")
    data = acquire_direct(cfg, StepTestDesign((1.0, 2.5), "both", duration_each_s=3.0, rest_s=2.0))
    assert 0.3 < data.noise_counts < 1.5
    result = fit_steps([data])
    assert result.joint.a2_kg == pytest.approx(TRUE_A2_KG, rel=0.02)
    assert result.joint.a3_ns_per_m == pytest.approx(TRUE_A3_NS_PER_M, rel=0.02)
    ramps = fit_friction([acquire_direct(cfg, FrictionTestDesign(peak_volts=1.6, ramp_s=6.0))])
    assert ramps.static_neg_n == pytest.approx(TRUE_STATIC_NEG_N, rel=0.10)
    assert ramps.coulomb_pos_n == pytest.approx(TRUE_COULOMB_POS_N, rel=0.10)
