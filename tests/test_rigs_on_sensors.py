"""Every shipped rig on its own sensors, through the product path: ``labd run trajectory --config …
--fast --set sim.exact_states=false`` (the sensors, their quantisation, the configured observer), its
figures checked against the thesis and the physics from the run's own summary and log.

The observer starts where the run starts: the rolling wheel rolling at ψ̇(0) = v/R, the Chapter 3
cart's pendulum at θ̇(0) = 15 rad/s; a simulated run that starts elsewhere than its observer is refused
in one line before anything moves.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from labd.cli import main
from labd.config import config_dir
from logs.reader import RunLog, open_log

PUSH = 'sim.disturbances=[{axis="psi", start_s=1.0, end_s=1.5, value=1.0}]'  # Chapter 4's push


def _run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], config: str, name: str, *args: str
) -> tuple[dict[str, Any], RunLog]:
    out = tmp_path / f"{name}.mcap"
    argv = [
        "run",
        "trajectory",
        "--config",
        str(config_dir() / config),
        "--fast",
        "--json",
        "--out",
        str(out),
        "--set",
        "sim.exact_states=false",
        *args,
    ]
    rc = main(argv)
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["faults"] == [] and summary["status"] == "done"
    return summary, open_log(out)


def _rerun_exact(capsys: pytest.CaptureFixture[str], log: Path) -> bool:
    rc = main(["replay", str(log), "--rerun", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    return bool(json.loads(captured.out.strip().splitlines()[-1])["rerun"]["exact"])


@pytest.mark.slow
def test_the_rolling_wheel_on_its_encoders_follows_the_figure_eight(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Scheme 1, 14 s: the contact point (the simulator's, (4.2)–(4.3)) within 1 cm of (4.6)–(4.7) and
    5 mm RMS; with the 1 N·m push on ψ over 1.0–1.5 s within 6 cm; both logs rerun bit-exactly."""
    calm, log = _run(tmp_path, capsys, "rolling-wheel.toml", "calm")
    assert calm["ticks"] == 7000
    assert calm["xy_max_path_error_m"] <= 0.01 and calm["xy_rms_path_error_m"] <= 0.005
    t = log.ticks()
    # the observer starts rolling, at the path's speed: |(ẋ_d, ẏ_d)(0)| = r ω √2 (4.6)–(4.7), over R
    r, omega, radius = 10.0, 0.5, 0.5  # Table 4.1
    assert t["dpsi_hat_radps"][0] == pytest.approx(r * omega * math.sqrt(2.0) / radius, rel=1e-12)
    # the encoders: 8000 counts a turn, so ψ moves in whole counts of 2π/8000 rad
    steps = np.diff(t["psi_rad"]) / (2.0 * math.pi / 8000.0)
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    assert np.any(t["psi_hat_rad"] != t["psi_rad"])  # the law is fed the observer's estimate
    pushed, _ = _run(tmp_path, capsys, "rolling-wheel.toml", "pushed", "--set", PUSH)
    assert pushed["xy_max_path_error_m"] <= 0.06
    assert pushed["xy_max_path_error_m"] > 5 * calm["xy_max_path_error_m"]  # the push shows
    assert _rerun_exact(capsys, tmp_path / "calm.mcap") and _rerun_exact(capsys, tmp_path / "pushed.mcap")


@pytest.mark.long
@pytest.mark.slow
def test_the_chapter3_cart_on_its_encoders_recovers_from_its_15_rad_s_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Table 3.2's run (θ̇(0) = 15 rad/s, 80 s at 1 kHz) through the EKF: the law's bound figures are the
    table's, the pendulum stays clear of the (2.19) singularity, the cart comes back to its path."""
    summary, log = _run(tmp_path, capsys, "chapter3-cart.toml", "ch3")
    t = log.ticks()
    assert len(t) == 80000
    assert t["dtheta_hat_radps"][0] == 15.0  # the observer starts where the run does
    assert float(np.max(t["bound_delta"])) == pytest.approx(23.3836, rel=0.01)  # Table 3.2's δ
    assert t["bound_c1"][0] == pytest.approx(100.0, rel=1e-3)
    assert t["bound_c2"][0] == pytest.approx(750.1, rel=1e-3)
    # (2.19) is singular where 2·kd11·l + 3·kd12·cos θ = 0: cos θ = 2·300·0.7 / (3·300) at K_Df
    singular = math.acos(2 * 300.0 * 0.7 / (3 * 300.0))
    assert summary["max_abs_pendulum_rad"] < 0.9 * singular
    assert float(np.min(t["bound_c3"])) == pytest.approx(129.97, rel=0.01)
    late = t["t_ns"] > 60e9  # back on the path after the kick's 4 m excursion (8.3 mm, as exact states)
    assert float(np.max(np.abs(t["x_m"][late] - t["x_d_m"][late]))) < 0.01


@pytest.mark.slow
def test_the_ball_and_beam_on_its_sensors_tracks_the_ball(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One period of (3.4) (21 s of the shipped 60 s, at 1 kHz) on the beam encoder and the 12-bit strip:
    0.49 mm RMS over 60 s (docs/rigs.md; 0.54 mm over this period, its start included), within half the
    strip's quarter-millimetre count of it."""
    _, log = _run(tmp_path, capsys, "ball-beam.toml", "ball", "--duration", str(2 * math.pi / 0.3))
    t = log.ticks()
    err = t["r_m"] - t["r_d_m"]
    count = 1.0 / 4096.0  # m per count of the strip
    assert float(np.sqrt(np.mean(err**2))) < 0.49e-3 + 0.5 * count
    assert float(np.max(np.abs(err))) < 6 * count


@pytest.mark.slow
def test_the_lab_cart_on_its_encoders_tracks_as_docs_tuning_says(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The default rig (friction, anti-stiction, the disturbance observer): 0.80 mm RMS (docs/tuning.md);
    its path starts at rest, so its observer does too."""
    summary, log = _run(tmp_path, capsys, "lab-cart.toml", "lab")
    assert summary["rms_tracking_error_m"] < 1.0e-3
    t = log.ticks()
    assert t["dx_hat_mps"][0] == 0.0 and t["dtheta_hat_radps"][0] == 0.0


@pytest.mark.parametrize(
    ("config", "override", "message"),
    [
        (
            "rolling-wheel.toml",
            "sim.initial.dpsi_radps=0.0",
            "starts at dpsi_hat_radps = 14.1421 rad/s, the run at sim.initial.dpsi_radps = 0 rad/s",
        ),
        (
            "lab-cart.toml",
            "sim.initial.pendulum_rate_radps=2.0",
            "starts at dtheta_hat_radps = 0 rad/s, the run at sim.initial.pendulum_rate_radps = 2 rad/s",
        ),
    ],
)
def test_a_start_the_observer_does_not_know_is_refused_in_one_line(
    config: str, override: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x.mcap"
    rc = main(
        [
            "run",
            "trajectory",
            "--config",
            str(config_dir() / config),
            "--fast",
            "--duration",
            "1",
            "--out",
            str(out),
            "--set",
            "sim.exact_states=false",
            "--set",
            override,
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("labd: error: observer: ") and err.count("\n") == 1, err
    assert message in err and "set observer.initial_rates = [" in err
    assert not out.exists()  # refused before anything moved


def test_initial_rates_of_the_wrong_size_are_refused_naming_the_axes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(
        [
            "run",
            "trajectory",
            "--config",
            str(config_dir() / "chapter3-cart.toml"),
            "--fast",
            "--duration",
            "1",
            "--out",
            str(tmp_path / "x.mcap"),
            "--set",
            "observer.initial_rates=[15.0]",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "observer.initial_rates: [15.0] has 1 values; rig ideal-cart needs 2" in err
    assert "(x m/s, theta rad/s)" in err


@pytest.mark.parametrize("kind", ["luenberger", "disturbance-kalman", "extended"])
def test_every_observer_kind_starts_the_wheel_rolling_at_the_paths_speed(kind: str) -> None:
    """The first estimate: the measured angles and the figure eight's rates at t = 0, for any observer."""
    from labd.assembly import build_pipeline
    from labd.config import load_config

    cfg = load_config(
        config_dir() / "rolling-wheel.toml", overrides=["sim.exact_states=false", f'observer.kind="{kind}"']
    )
    pipe = build_pipeline(cfg)
    pipe.reset()
    phi0 = round(math.pi / 4 * 8000 / (2 * math.pi))  # counts of φ(0) = π/4 (4.6)–(4.7)
    pipe.observe([0, 0, phi0], [0.0, 0.0])
    rates = [pipe.record[i] for i in pipe.layout.rate_estimate]
    r, omega, radius = 10.0, 0.5, 0.5  # Table 4.1: |(ẋ_d, ẏ_d)(0)| = r ω √2
    assert rates[0] == pytest.approx(r * omega * math.sqrt(2.0) / radius, rel=1e-12)
    assert abs(rates[2]) < 1e-12  # φ̇_d(0) = 0: ẍ_d(0) = ÿ_d(0) = 0
    assert pipe.record[pipe.layout.estimate[2]] == pytest.approx(math.pi / 4, abs=2 * math.pi / 8000)
    pipe.reset()  # and again after a reset (a rerun's fresh start)
    pipe.observe([0, 0, phi0], [0.0, 0.0])
    assert [pipe.record[i] for i in pipe.layout.rate_estimate] == rates
