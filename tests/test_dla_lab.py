"""The lab cart (configs/lab-cart.toml) in closed loop with the simulator: tracking, friction, runaway."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pinned import THESIS

from labd.config import load_config
from labd.simulate import simulate

FAST_POLES = "observer.poles=[-30, -32, -34, -36]"  # what the robust variant needs (docs/thesis.md)
THESIS_POLES = "observer.poles=[-10, -11, -12, -13]"  # Table 5.2
# seven encoder zero-offset pairs (fractions of a count on the cart and pendulum grids)
OFFSETS = [(i / 7, ((3 * i) % 7) / 7 + 0.05) for i in range(7)]


def test_frictionless_exact_states_tracks_within_2_mm() -> None:
    """400 Hz, 60 s, x_d = 0.2(1 − cos 0.25t), exact states: RMS < 2 mm (a check of this law: 1.64 mm)."""
    cfg = load_config(overrides=[*THESIS, "sim.friction.enabled=false"])
    assert cfg.loop.rate_hz == 400 and cfg.loop.duration_s == 60
    res = simulate(cfg, exact_states=True, antistiction=False)
    assert res.fault is None
    assert res.rms_error_m < 2e-3
    assert res.max_abs_volts < 0.1  # the lab trajectory needs at most ~0.085 V without friction


def test_antistiction_improves_the_friction_run_at_least_5x() -> None:
    """Friction on, observer in the loop, thesis observer poles: the feed-forward is worth ≥ 5×."""
    cfg = load_config(overrides=[*THESIS, THESIS_POLES])
    assert cfg.sim.friction.enabled
    with_ff = simulate(cfg, antistiction=True)
    without = simulate(cfg, antistiction=False)
    assert with_ff.fault is None
    assert without.diverged or without.rms_error_m >= 5.0 * with_ff.rms_error_m
    assert with_ff.rms_error_m < 0.015


@pytest.mark.long
@pytest.mark.slow
def test_robust_dla_survives_seven_friction_runs_with_median_rms_at_most_6_mm() -> None:
    rms = []
    for cart_off, pend_off in OFFSETS:
        cfg = load_config(
            overrides=[
                *THESIS,
                FAST_POLES,
                f"sim.encoders.cart_offset_counts={cart_off}",
                f"sim.encoders.pendulum_offset_counts={pend_off}",
            ]
        )
        assert cfg.controller.dla.variant == "robust" and cfg.loop.duration_s == 60
        res = simulate(cfg)
        assert res.fault is None, (cart_off, pend_off, res.fault)
        assert not res.diverged
        assert res.max_abs_volts < 3.0
        rms.append(res.rms_error_m)
    assert float(np.median(rms)) <= 6e-3, rms


@pytest.mark.slow
def test_thesis_law_runaway_is_faulted_before_the_cart_moves_a_few_cm() -> None:
    """The appendix variant with (2.20) as printed: K_D runs away along its neutral direction (thesis.md);
    the fault comes while the cart is still on its path, and the robust default survives the same run."""
    faulted = 0
    for cart_off, pend_off in OFFSETS:
        base = [
            "controller.dla.coriolis=appendix",
            THESIS_POLES,
            f"sim.encoders.cart_offset_counts={cart_off}",
            f"sim.encoders.pendulum_offset_counts={pend_off}",
        ]
        res = simulate(load_config(overrides=[*THESIS, *base, "controller.dla.variant=thesis"]))
        if res.fault is None:
            continue
        faulted += 1
        assert res.fault_t_s is not None and "K_D ran away" in res.fault
        assert np.all(np.isfinite(res.records))
        assert res.volts_applied[-1] == 0.0
        assert np.max(np.abs(res.tracking_error_m)) < 0.05  # a few centimetres at most
        robust = simulate(load_config(overrides=base), duration_s=res.fault_t_s + 2.0)
        assert robust.fault is None
        break
    assert faulted == 1, "the thesis law with the appendix's Coriolis entry should run away in one of 7 runs"


def test_command_runaway_is_faulted_within_a_few_centimetres() -> None:
    """A destabilising law (the appendix gains with their sign flipped): fault before 3 cm of motion."""
    cfg = load_config(
        overrides=[
            "controller.kind=linear",
            "controller.linear.gains=[-10.5502, -15.7776, 100.3822, 31.3320]",
            "trajectory.amplitude_m=0",
            "sim.friction.enabled=false",
            "sim.initial.pendulum_angle_rad=0.01",
        ]
    )
    res = simulate(cfg, duration_s=10.0, antistiction=False)
    assert res.fault is not None and "ran away" in res.fault
    assert res.summary["max_abs_x_m"] < 0.03


def test_resting_cart_limit_cycle_is_bounded() -> None:
    """x_d = 0 after a 0.02 rad offset with friction: the hunting stays within ~1 cm half peak-to-peak."""
    cfg = load_config(
        overrides=[FAST_POLES, "trajectory.amplitude_m=0", "sim.initial.pendulum_angle_rad=0.02"]
    )
    res = simulate(cfg, duration_s=30.0)
    late = res.x_m[res.t_s > 15.0]
    half_p2p = 0.5 * (late.max() - late.min())
    assert res.fault is None
    assert 1e-4 < half_p2p < 0.012  # it does hunt (stick-slip), but boundedly


def test_run_plot_is_a_png(tmp_path: Path) -> None:
    res = simulate(load_config(overrides=THESIS), duration_s=2.0)
    path = res.plot(tmp_path / "run.png")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000
