"""The rolling wheel of Chapter 4 through labd itself: its config, the loop, the simulator's contact point
(4.2)–(4.3), the disturbance schedule logged per tick, the summary's XY and orientation errors, plots,
replay, the navigator, the REST API, and the bad inputs.

One module-scoped set of runs is shared by the asserts: the three controllers for 4 s without the push
and for 6 s with Chapter 4's 1 N·m on ψ over 1.0–1.5 s (long enough for the feed-forward to be metres
off and for both DLA schemes to have recovered), and DLA with the navigator on the pushed run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cart_schema import CART_SCHEMA
from dashboard_support import labd_serve

from labd.cli import main as labd_main
from labd.config import config_dir, load_config
from labd.core.errors import ConfigError, TrajectoryError
from labd.loopproc import run_in_process
from labd.replay import rerun
from labd.runs import RunSpec, RunState
from logs.plots import write_run_plots
from logs.reader import RunLog, open_log
from rigs.rolling_wheel import integrate_contact_xy

pytestmark = pytest.mark.long  # the module's runs: 38 s of the figure eight at 500 Hz

WHEEL = config_dir() / "rolling-wheel.toml"
PUSH = 'sim.disturbances=[{axis="psi", start_s=1.0, end_s=1.5, value=1.0}]'
LAW = 'rig.plant.theta_desired="law"'
NAV = "rig.plant.navigator.enabled=true"
R_M, OMEGA, RADIUS_M = 10.0, 0.5, 0.5  # Table 4.1
RUNS: dict[str, tuple[str, float, tuple[str, ...]]] = {
    "feedforward": ("feedforward", 4.0, ()),
    "dla": ("dla", 4.0, ()),
    "dla-law": ("dla", 4.0, (LAW,)),
    "feedforward-push": ("feedforward", 6.0, (PUSH,)),
    "dla-push": ("dla", 6.0, (PUSH,)),
    "dla-law-push": ("dla", 6.0, (LAW, PUSH)),
    "dla-nav-push": ("dla", 6.0, (NAV, PUSH)),
}


def _run(path: Path, controller: str, duration_s: float, *overrides: str) -> tuple[dict[str, Any], RunLog]:
    cfg = load_config(WHEEL, overrides=list(overrides))
    spec = RunSpec(realtime=False, out=path, controller=controller, duration_s=duration_s)
    result = run_in_process(cfg, spec)
    assert result.state is RunState.DONE, result.summary.get("faults")
    return result.summary, open_log(path)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[dict[str, Any], RunLog]]:
    tmp = tmp_path_factory.mktemp("wheel")
    return {name: _run(tmp / f"{name}.mcap", c, d, *o) for name, (c, d, o) in RUNS.items()}


def _independent_xy_errors(log: RunLog) -> tuple[np.ndarray, np.ndarray]:
    """‖(x, y) − (x_d, y_d)‖ from the logged states alone: (4.2)–(4.3) by the trapezoidal rule from the
    logged ψ̇ and φ, against (4.6)–(4.7) in closed form; and the simulator's own contact point's."""
    t = log.ticks()
    t_s = t["t_ns"] * 1e-9
    q = np.stack([t["psi_rad"], t["theta_rad"], t["phi_rad"]], axis=1)
    dq = np.stack([t["dpsi_hat_radps"], t["dtheta_hat_radps"], t["dphi_hat_radps"]], axis=1)
    xy = integrate_contact_xy(t_s, q, dq, RADIUS_M)
    xy_d = np.stack([R_M * np.sin(OMEGA * t_s), R_M * np.sin(OMEGA * t_s) * np.cos(OMEGA * t_s)], axis=1)
    sim = np.stack([t["contact_x_m"], t["contact_y_m"]], axis=1)
    return np.linalg.norm(xy - xy_d, axis=1), np.linalg.norm(sim - xy_d, axis=1)


@pytest.mark.slow
def test_every_controller_tracks_the_figure_eight_without_the_push(runs: dict[str, Any]) -> None:
    for name in ("feedforward", "dla", "dla-law"):
        s, log = runs[name]
        assert s["contact_xy_source"] == "simulator"
        assert s["xy_max_path_error_m"] < 0.03, (name, s)  # centimetres at most
        assert s["orientation_end_error_rad"] < 0.02, (name, s)
        # no schedule: the log has no disturbance field (the layout of runs without one is unchanged)
        assert not [f for f in log.schema.names if "disturbance" in f]


@pytest.mark.slow
def test_the_push_throws_the_feedforward_off_for_good_and_dla_recovers(runs: dict[str, Any]) -> None:
    """Chapter 4 (Figures 4.6–4.11): the feed-forward ends metres off its path; both DLA schemes bring
    ψ, θ, φ back, the contact point staying centimetres off (x, y are open loop in (4.2)–(4.3))."""
    ff, _ = runs["feedforward-push"]
    assert ff["xy_end_path_error_m"] > 1.0 and ff["xy_rms_path_error_m"] > 0.5, ff
    assert ff["orientation_end_error_rad"] > 0.5, ff
    for name in ("dla-push", "dla-law-push"):
        s, log = runs[name]
        assert s["orientation_end_error_rad"] < 0.01, (name, s)
        assert 0.005 < s["xy_end_path_error_m"] < 0.1, (name, s)  # the offset the thesis discusses
        assert log.ticks()["kd33"].max() > 5.0  # K_D moves far from K_Df (kd33 = 2) …
    # the navigator steers the contact point back onto the figure eight
    nav, log = runs["dla-nav-push"]
    dla = runs["dla-push"][0]
    assert nav["xy_end_path_error_m"] < dla["xy_end_path_error_m"] / 5, (nav, dla)
    assert nav["orientation_end_error_rad"] < 0.01, nav
    corr = log.ticks()["heading_correction_rad"]
    assert 0.001 < np.max(np.abs(corr)) <= 0.3  # it steered, within max_correction_rad
    assert np.all(runs["dla-push"][1].ticks()["heading_correction_rad"] == 0.0)  # off by default


@pytest.mark.slow
def test_the_disturbance_is_logged_per_tick(runs: dict[str, Any]) -> None:
    t = runs["dla-push"][1].ticks()
    t_s = t["t_ns"] * 1e-9
    on = (t_s >= 1.0 - 1e-9) & (t_s < 1.5 - 1e-9)
    np.testing.assert_array_equal(t["psi_disturbance_nm"], np.where(on, 1.0, 0.0))
    assert int(on.sum()) == 250  # 0.5 s at 500 Hz
    assert "theta_disturbance_nm" not in t.dtype.names  # only the scheduled axis


@pytest.mark.slow
def test_the_summary_xy_error_agrees_with_the_logged_states(runs: dict[str, Any]) -> None:
    for name in ("feedforward-push", "dla-push", "dla-nav-push"):
        s, log = runs[name]
        odo, sim = _independent_xy_errors(log)
        # the simulator's contact point (RK4 with the plant) is the summary's, exactly
        assert s["xy_max_path_error_m"] == pytest.approx(float(sim.max()), rel=1e-9)
        assert s["xy_rms_path_error_m"] == pytest.approx(float(np.sqrt(np.mean(sim**2))), rel=1e-9)
        # and the trapezoid over the logged 500 Hz states agrees with it to a fraction of a millimetre
        assert abs(s["xy_max_path_error_m"] - float(odo.max())) < 2e-4, name
        assert abs(s["xy_rms_path_error_m"] - float(np.sqrt(np.mean(odo**2)))) < 2e-4, name
        t = log.ticks()
        end = {a: float(t[f"{a}_rad"][-1] - t[f"{a}_d_rad"][-1]) for a in ("psi", "theta", "phi")}
        for a, e in end.items():
            assert s[f"{a}_end_error_rad"] == pytest.approx(e, abs=1e-15)
        assert s["orientation_end_error_rad"] == pytest.approx(max(abs(e) for e in end.values()))
        # the law's odometry follows the true contact point
        drift = np.hypot(t["contact_x_hat_m"] - t["contact_x_m"], t["contact_y_hat_m"] - t["contact_y_m"])
        assert np.max(drift) < 1e-3


@pytest.mark.slow
def test_wheel_logs_rerun_bit_exactly(runs: dict[str, Any]) -> None:
    for name in ("feedforward-push", "dla-law-push", "dla-nav-push"):
        res = rerun(runs[name][1])
        assert res.exact and res.law_ticks == 3000, (name, res.field_max_abs_diff)
        diff = res.field_max_abs_diff
        assert diff["contact_x_hat_m"] == 0.0 and diff["heading_correction_rad"] == 0.0, name


@pytest.mark.slow
def test_plots_show_the_path_and_compare_runs(runs: dict[str, Any], tmp_path: Path, capsys: Any) -> None:
    paths = write_run_plots(runs["dla-push"][1], tmp_path / "one")
    assert {p.name for p in paths} >= {"psi.png", "theta.png", "phi.png", "contact.png"}
    logs = [str(runs[n][1].path) for n in ("dla-push", "dla-nav-push", "feedforward-push")]
    assert labd_main(["logs", "compare", *logs, "--plots", str(tmp_path / "cmp"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {Path(p).name for p in out["plots"]} == {
        "compare-psi.png",
        "compare-theta.png",
        "compare-phi.png",
        "compare-contact.png",
    }
    for p in out["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = out["runs"]
    assert rows["feedforward-push"]["xy_end_path_error_m"] > 1.0 > rows["dla-push"]["xy_end_path_error_m"]


@pytest.mark.slow
def test_the_cart_logs_its_push_and_compare_refuses_other_rigs(
    runs: dict[str, Any], tmp_path: Path, capsys: Any
) -> None:
    """Every rig logs its schedule: the cart's simulator pushes its cart row and logs x_disturbance_n;
    without a schedule a cart log has exactly the layout cart logs always had (the lab cart as it was
    before its tuned default: thesis constants, Luenberger observer, no integral state)."""
    push = 'sim.disturbances=[{axis="x", start_s=0.1, end_s=0.2, value=5.0}]'
    from pinned import THESIS as thesis

    plain, pushed = tmp_path / "cart.mcap", tmp_path / "cart-push.mcap"
    for path, extra in ((plain, thesis), (pushed, [*thesis, push])):
        spec = RunSpec(realtime=False, out=path, duration_s=0.4)
        result = run_in_process(load_config(overrides=extra), spec)
        assert result.state is RunState.DONE
    assert open_log(plain).schema.names == CART_SCHEMA.names
    t = open_log(pushed).ticks()
    assert open_log(pushed).schema.names == (*CART_SCHEMA.names, "x_disturbance_n")
    t_s = t["t_ns"] * 1e-9
    np.testing.assert_array_equal(t["x_disturbance_n"], np.where((t_s >= 0.1) & (t_s < 0.2 - 1e-9), 5.0, 0.0))
    assert rerun(open_log(pushed)).exact
    assert labd_main(["logs", "compare", str(pushed), str(runs["dla"][1].path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["labd: error: compare: the logs are of different rigs (lab-cart, rolling-wheel)"], err


def test_paths_the_wheel_cannot_follow_are_refused_before_the_run(capsys: Any) -> None:
    from labd.assembly import build_pipeline

    cases = {
        "rig.plant.max_tilt_rad=0.3": r"tilts the wheel to \|θ_d\| = 0\.377\d rad, beyond max_tilt_rad 0\.3",
        "trajectory.radius_m=30.0": r"needs \|ψ̇_d\| = 42\.43 rad/s, above max_rolling_rate_radps 40 rad/s",
        "rig.plant.max_torque_nm=5.0": r"needs \|τ\| = 5\.1\d N·m at t = 0\.3\d* s, above max_torque_nm 5",
    }
    for override, message in cases.items():
        with pytest.raises(TrajectoryError, match=message):
            build_pipeline(load_config(WHEEL, overrides=[override]))
    with pytest.raises(
        ConfigError, match=r"sim\.disturbances\[0\]\.axis: 'x' is not an axis of rig rolling-wheel"
    ):
        build_pipeline(load_config(WHEEL, overrides=[PUSH.replace('"psi"', '"x"')]))
    # the command line says so in one line, before anything moves
    assert labd_main(["run", "trajectory", "--config", str(WHEEL), "--fast", "--set", override]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("labd: error: trajectory figure eight"), err


def test_a_wheel_tipping_over_faults_with_zero_torque(tmp_path: Path) -> None:
    """A 20 N·m shove on the tilt axis drives θ past safety.limits.theta = 0.5 rad: the run fails on the
    limit and the tick that latches it, and every one after it, applies 0 N·m."""
    shove = 'sim.disturbances=[{axis="theta", start_s=0.2, end_s=1.0, value=20.0}]'
    cfg = load_config(WHEEL, overrides=[shove])
    spec = RunSpec(realtime=False, out=tmp_path / "tip.mcap", controller="feedforward", duration_s=2.0)
    result = run_in_process(cfg, spec)
    assert result.state is RunState.FAILED
    (fault,) = result.summary["faults"]
    assert fault["name"] == "axis_limit" and "theta" in fault["message"] and fault["t_s"] > 0.2, fault
    t = open_log(tmp_path / "tip.mcap").ticks()
    assert t["fault"][-1] != 0 and t["tau_psi_nm_applied"][-1] == 0.0 and t["tau_theta_nm_applied"][-1] == 0.0
    assert abs(t["theta_rad"][-1]) > 0.5 - 0.05
    assert t["theta_disturbance_nm"].max() == 20.0


@pytest.mark.slow
def test_the_rest_api_runs_the_wheel(tmp_path: Path) -> None:
    """`labd serve` with the wheel's config and the push (the simulator is the daemon's own: a request
    may not change it): POST /runs, and the summary and the log come back."""
    with labd_serve(tmp_path, "--config", str(WHEEL), "--set", PUSH) as srv, srv.client() as c:
        body = {"kind": "trajectory", "duration_s": 2.0, "controller": "dla", "realtime": False}
        r = c.post("/runs", json=body)
        assert r.status_code == 201, r.text
        run_id = r.json()["run_id"]
        srv.wait_idle(120.0)
        run = c.get(f"/runs/{run_id}").json()
        assert run["state"] == "done", run
        s = run["summary"]
        assert s["rig"] == "rolling-wheel" and s["contact_xy_source"] == "simulator"
        assert 0.0 < s["xy_max_path_error_m"] < 0.05 and s["ticks"] == 1000
        got = c.get(f"/runs/{run_id}/log")
        assert got.status_code == 200
        path = tmp_path / "api.mcap"
        path.write_bytes(got.content)
        t = open_log(path).ticks()
        assert t["psi_disturbance_nm"].max() == 1.0
        assert math.isclose(float(t["contact_x_d_m"][-1]), R_M * math.sin(OMEGA * t["t_ns"][-1] * 1e-9))
        bad = c.post("/runs", json={"kind": "trajectory", "overrides": {"trajectory.radius_m": 30.0}})
        assert bad.status_code == 422 and "max_rolling_rate_radps" in bad.text, bad.text
