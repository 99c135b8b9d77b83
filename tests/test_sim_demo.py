"""``labd sim demo`` (what ``make run`` does for now): its figures against the physics it reports."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from labd.cli import main


def test_sim_demo_figures_match_the_thesis(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "demo", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    off, on = out["steps"]
    assert not off["friction"] and on["friction"]
    assert off["volts"] == pytest.approx(3.0, abs=20 / 4096)
    for step in (off, on):
        assert step["steady_velocity_mps"] == pytest.approx(step["predicted_velocity_mps"], rel=1e-4)
        assert step["time_constant_s"] == pytest.approx(step["predicted_time_constant_s"], rel=2e-3)
    # Coulomb friction takes F_c/A3 = 2.5/6.4777 m/s off the steady velocity
    assert off["steady_velocity_mps"] - on["steady_velocity_mps"] == pytest.approx(2.5 / 6.4777, rel=1e-3)
    swing = out["swing"]
    assert swing["cart_stuck_fraction"] == 1.0
    assert swing["period_s"] == pytest.approx(swing["exact_period_s"], rel=1e-4)
    assert swing["period_s"] > 1.05 * swing["linear_period_s"]  # a large swing is slower
    assert abs(swing["energy_change_rel"]) < 1e-9
    fall = out["fall"]
    assert fall["fall_time_s"] == pytest.approx(fall["held_fall_time_s"], rel=1e-2)
    assert fall["cart_breaks_loose_s"] is not None and fall["cart_breaks_loose_s"] < fall["fall_time_s"]


def test_sim_demo_prints_tables_and_takes_overrides(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    png = tmp_path / "demo.png"
    assert (
        main(["sim", "demo", "--set", "sim.friction.enabled=false", "--volts", "2", "--plot", str(png)]) == 0
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    text = capsys.readouterr().out
    assert "On blocks" in text and "swing period" in text and "time to horizontal" in text
    assert "2.002 V step" in text  # 2 V after the 12-bit DAC: code 410 of ±2048
    assert "│ on " not in text and text.count("│ off ") == 2  # friction switched off in both rows


def test_sim_demo_bad_override_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "demo", "--set", "sim.friction.static_pos_n=-1"]) == 2
    err = capsys.readouterr().err
    assert "sim.friction.static_pos_n: -1 is not >= 0 (newtons" in err
