"""Controller plugins through the real loop: the example package installed for real, the registry,
parameter validation, and the simplex supervisor against misbehaving laws on the simulator (friction,
sensors and observer in the loop, 400 Hz)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from plugin_support import MISBEHAVING_LAWS, example_plugins_installed

from controllers import registry
from controllers.simplex import Limit, Mode, Reason, lqr_certificate
from labd.cli import main
from labd.config import load_config
from labd.core.errors import ConfigError
from labd.simulate import simulate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", autouse=True)
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    with example_plugins_installed(tmp_path_factory.mktemp("plugins")) as target:
        yield target


@pytest.fixture(scope="module")
def bad_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("bad") / "bad_laws.py"
    path.write_text(MISBEHAVING_LAWS)
    return path


def _cfg(*extra: str) -> object:
    return load_config(overrides=["log.dir='runs'", *extra])


def test_the_registry_lists_built_ins_and_installed_plugins_with_their_origin() -> None:
    names = registry.installed_names()
    assert names[:4] == ["dla", "linear", "lqr", "feedforward"]
    assert {"pd", "lqr-plugin", "ball-beam-poles"} <= set(names)
    origin = {e.name: e.origin for e in registry.entries()}
    assert origin["lqr"] == "built-in"
    assert origin["pd"].startswith("plugin labd_example_controllers.pd:PlainPD (labd-example-controllers)")


def test_plugin_parameters_are_validated_by_the_plugins_model_in_one_line() -> None:
    with pytest.raises(ConfigError) as err:
        _cfg('controller.kind="pd"', 'controller.pd.kp_x="stiff"')
    text = str(err.value)
    assert "\n" not in text
    assert "controller.pd.kp_x: 'stiff'" in text and "(V/m on the cart's position error)" in text
    assert "(plugin pd)" in text
    with pytest.raises(ConfigError, match=r"controller\.pd\.gain: unknown key"):
        _cfg("controller.pd.gain=1.0")
    with pytest.raises(ConfigError, match=r"controller\.nosuch: unknown key"):
        _cfg("controller.nosuch.k=1.0")
    cfg = _cfg('controller.kind="pd"', "controller.pd.kp_x=9.5")
    assert cfg.controller.__pydantic_extra__["pd"]["kp_x"] == 9.5  # type: ignore[attr-defined,index]


def test_a_config_or_a_client_never_names_a_file(bad_file: Path) -> None:
    with pytest.raises(ConfigError, match=r"controller\.kind: .* is a file; only `labd run trajectory"):
        _cfg(f'controller.kind="{bad_file}:Flipped"')
    with pytest.raises(ConfigError, match="controller: 'os:system' is not a controller name"):
        registry.check_installed("os:system")
    with pytest.raises(ConfigError, match=r"unknown controller 'nosuch'; available: dla, linear"):
        _cfg('controller.kind="nosuch"')


@pytest.mark.long
def test_the_lqr_plugin_tracks_bit_identically_and_is_never_taken_over_in_60_s() -> None:
    cfg = _cfg()
    builtin = simulate(cfg, controller="lqr", duration_s=60.0)
    plugin = simulate(cfg, controller="lqr-plugin", duration_s=60.0)
    assert builtin.fault is None and plugin.fault is None
    assert len(plugin.t_s) == len(builtin.t_s) == 24_000
    np.testing.assert_array_equal(plugin.volts_applied, builtin.volts_applied)
    np.testing.assert_array_equal(plugin.true_state, builtin.true_state)
    assert not plugin.field("supervisor_mode").any()  # never on the fallback
    assert not plugin.field("supervisor_reason").any()
    np.testing.assert_array_equal(plugin.field("candidate_volts"), plugin.field("volts_law"))
    assert np.isfinite(plugin.field("supervisor_ratio")).all()


@pytest.mark.parametrize(
    ("law", "t_bad", "reason"),
    [
        ("Flipped", None, Reason.CERTIFICATE),
        ("RaisesAfter2s", 2.0, Reason.RAISED),
        ("NanAfter1s", 1.0, Reason.NON_FINITE),
        ("TwiceTheLimit", 1.0, Reason.OUT_OF_RANGE),
    ],
)
def test_a_misbehaving_plugin_is_taken_over_and_the_rig_stays_safe(
    bad_file: Path, law: str, t_bad: float | None, reason: Reason
) -> None:
    kind = registry.load_file(f"{bad_file}:{law}")
    cfg = _cfg()
    res = simulate(cfg, controller=kind, duration_s=6.0)
    assert res.fault is None, res.fault  # no safety fault: the run ends done
    assert len(res.t_s) == 2400
    assert res.summary["max_abs_theta_rad"] <= 0.5 * cfg.safety.pendulum_limit_rad  # type: ignore[attr-defined]
    assert res.summary["max_abs_x_m"] <= 0.5 * cfg.safety.travel_limit_m  # type: ignore[attr-defined]
    mode = res.field("supervisor_mode")
    reasons = res.field("supervisor_reason")
    assert mode.any()
    first = int(np.argmax(mode == Mode.FALLBACK))
    assert reasons[first] == reason
    if t_bad is not None:
        # the fallback acts on the tick where the problem appears, not one later
        k_bad = int(np.argmax(res.t_s >= t_bad - 1e-9))
        assert first == k_bad and not mode[:first].any()
        assert (mode[k_bad:] == Mode.FALLBACK).all()  # it never answers well again: no hand-back
        expect = np.nan if reason is not Reason.OUT_OF_RANGE else 2.0 * cfg.safety.max_volts  # type: ignore[attr-defined]
        if reason is Reason.OUT_OF_RANGE:
            assert (res.field("candidate_volts")[k_bad:] == expect).all()
        else:
            assert np.isnan(res.field("candidate_volts")[k_bad:]).all()
        assert (np.abs(res.volts_applied) <= cfg.safety.max_volts).all()  # type: ignore[attr-defined]


def test_the_plain_pd_tips_into_the_supervisor_on_the_shipped_trajectory() -> None:
    res = simulate(_cfg(), controller="pd", duration_s=20.0)
    assert res.fault is None
    share = float(res.field("supervisor_mode").mean())
    assert share > 0.1
    switches = int(np.count_nonzero(np.diff(res.field("supervisor_mode"))))
    assert switches >= 2  # taken over, handed back after the dwell, taken over again


def test_the_certificate_is_the_largest_level_set_inside_the_limits() -> None:
    """Independent of the c = min h²/(aᵀP⁻¹a) formula: points on the boundary eᵀPe = c, mapped through
    a Cholesky factor of P, never leave a limit, and the binding one is touched."""
    rig_cfg = _cfg()
    from labd.assembly import rig_model

    rig = rig_model(rig_cfg)  # type: ignore[arg-type]
    a, b = rig.linearized()
    rows = [Limit("x", np.array([1.0, 0, 0, 0]), 0.2), Limit("theta", np.array([0, 1.0, 0, 0]), 0.6)]
    cert = lqr_certificate(a, b, [2500.0, 100.0, 0.0, 0.0], 1.0, 1 / 400, rows, 10.0, 0.5)
    chol = np.linalg.cholesky(cert.p)
    rng = np.random.default_rng(7)
    z = rng.normal(size=(200_000, 4))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    e = np.linalg.solve(chol.T, z.T).T * math.sqrt(cert.c)  # eᵀPe = c on every row
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", e, cert.p, e), cert.c, rtol=1e-9)
    worst = {
        "x": np.abs(e[:, 0]).max() / 0.1,
        "theta": np.abs(e[:, 1]).max() / 0.3,
        "input 0": np.abs(e @ cert.k[0]).max() / 5.0,
    }
    assert max(worst.values()) <= 1.0 + 1e-9
    assert worst[cert.binding] > 0.99  # the largest such level: one limit is reached
    a_cl = cert.a_d - cert.b_d @ cert.k  # and the fallback's closed loop decreases V from the boundary
    v_next = np.einsum("ij,jk,ik->i", e @ a_cl.T, cert.p, e @ a_cl.T)
    assert (v_next < cert.c).all()


def test_a_rig_without_room_for_a_certificate_refuses_the_supervisor_in_one_line() -> None:
    cfg = _cfg('controller.kind="pd"', "safety.travel_limit_m=0.1")
    from labd.assembly import build_pipeline

    with pytest.raises(ConfigError) as err:
        build_pipeline(cfg)  # type: ignore[arg-type]
    assert "supervisor: no certificate: the limit x (travel) leaves no room" in str(err.value)
    assert "supervisor.enabled = false" in str(err.value)


def test_labd_controllers_lists_and_runs_a_file_from_the_command_line(
    bad_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["controllers"]) == 0
    out = capsys.readouterr().out
    assert "lqr-plugin" in out and "built-in" in out
    rc = main(
        [
            "run",
            "trajectory",
            "--controller",
            f"{bad_file}:TwiceTheLimit",
            "--fast",
            "--duration",
            "2",
            "--set",
            "log.dir='runs'",
            "--json",
        ]
    )
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["status"] == "done" and summary["faults"] == []
    assert summary["supervisor_switches"] == 1
    assert summary["supervisor_first_reason"] == "out-of-range"
    assert summary["supervisor_first_t_s"] == pytest.approx(1.0)
    assert 0.45 < summary["supervisor_fallback_share"] < 0.55


def test_labd_controllers_check_reports_the_plugin_offline(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["controllers", "check", "lqr-plugin", "--duration", "2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ended"] == "done" and report["ticks"] == 800
    assert report["raised_ticks"] == report["non_finite_ticks"] == report["out_of_range_ticks"] == 0
    assert report["supervisor_fallback_share"] == 0.0
    assert 0 < report["call_p50_us"] < report["budget_us"] == 2500.0
    assert report["certificate"]["c"] > 0


def test_replay_rerun_reproduces_the_supervisors_decisions_from_the_logged_answers(tmp_path: Path) -> None:
    from labd.loopproc import run_in_process
    from labd.replay import rerun
    from labd.runs import RunSpec
    from logs.reader import open_log

    cfg = load_config(overrides=[f"log.dir='{tmp_path}'"])
    result = run_in_process(cfg, RunSpec(kind="trajectory", controller="pd", duration_s=20.0), "sim")
    assert result.state.value == "done" and result.summary["supervisor_switches"] >= 2
    log = open_log(result.log_path)
    res = rerun(log)
    assert res.exact, res.field_max_abs_diff
    compared = set(res.field_max_abs_diff)
    assert {"supervisor_mode", "supervisor_reason", "supervisor_ratio", "volts_cmd"} <= compared
    # "what if": a tighter acceptance level takes over sooner, on the same logged answers
    tighter = rerun(log, ["supervisor.rho=0.2", "supervisor.handback_ratio=0.1"])
    assert not tighter.exact
    mode = tighter.records["supervisor_mode"]
    logged = log.ticks()["supervisor_mode"]
    assert int(np.argmax(mode == 1)) < int(np.argmax(logged == 1))
    # the plots shade the fallback's stretches: as many as the log has switches to it
    from logs.plots import fallback_windows, write_run_plots

    ticks = log.ticks()
    t = (ticks["t_ns"] - ticks["t_ns"][0]) * 1e-9
    windows = fallback_windows(ticks, t)
    to_fallback = int(np.count_nonzero(np.diff(np.concatenate([[0.0], logged])) > 0))
    assert len(windows) == to_fallback > 0
    assert windows[0][0] == pytest.approx(result.summary["supervisor_first_t_s"])
    paths = write_run_plots(log, tmp_path / "plots")
    assert {p.name for p in paths} >= {"cart.png", "volts.png"}
