"""The loop on the simulated clock: every tick logged, the same physics as the plain closed-loop sim."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cart_schema import CART_SCHEMA
from pinned import THESIS

from hw.sim import CartSimBackend
from labd.config import backend_setup, load_config
from labd.core.errors import ConfigError, LogError
from labd.loop import Pacing, RunRefused, choose_pacing
from labd.loopproc import run_in_process
from labd.runs import SUMMARY_KEYS, RunSpec, RunState, VoltageProfile, resolve_run
from labd.simulate import simulate
from logs.reader import open_log


def test_fast_run_logs_every_tick_and_matches_the_study_simulation(tmp_path: Path) -> None:
    cfg = load_config()
    result = run_in_process(cfg, RunSpec(duration_s=4.0, realtime=False, out=tmp_path / "fast.mcap"))
    assert result.state is RunState.DONE
    s = result.summary
    assert set(SUMMARY_KEYS) <= set(s)
    assert s["ticks"] == s["ticks_logged"] == 1600 and s["pacing"] == "simulated"
    ticks = open_log(tmp_path / "fast.mcap").ticks()
    assert len(ticks) == 1600
    np.testing.assert_array_equal(ticks["seq"], np.arange(1600))
    np.testing.assert_array_equal(ticks["t_ns"], np.round(np.arange(1600) * 2.5e6).astype(np.int64))
    assert np.all(ticks["fault"] == 0)
    # the studies' simulation drives the same tick (labd.simulate runs execute_run): the same run, bit
    # for bit, with the plant's true state beside it (within one encoder count of the measured x)
    ref = simulate(cfg, duration_s=4.0)
    np.testing.assert_array_equal(ticks["volts_applied"], ref.volts_applied)
    np.testing.assert_array_equal(ticks["x_m"], ref.field("x_m"))
    np.testing.assert_array_equal(ticks["x_d_m"], ref.field("x_d_m"))
    assert np.max(np.abs(ref.x_m - ticks["x_m"])) <= 1 / cfg.rig.encoders.cart_counts_per_m
    # a run that ends normally commands 0 V on its last tick, so the log shows the rig left safe
    assert ticks["volts_applied"][-1] == 0.0 and np.any(ticks["volts_applied"][:-1] != 0.0)
    # and the summary figures are the log's
    err = ticks["x_m"] - ticks["x_d_m"]
    assert s["rms_tracking_error_m"] == pytest.approx(float(np.sqrt(np.mean(err**2))), rel=1e-12)
    assert s["max_abs_volts"] == pytest.approx(float(np.max(np.abs(ticks["volts_applied"]))))
    assert s["max_abs_pendulum_rad"] == pytest.approx(float(np.max(np.abs(ticks["theta_rad"]))))


def test_open_loop_profile_run_on_blocks(tmp_path: Path) -> None:
    profile = VoltageProfile(((0.25, 0.0, 0.0), (0.5, 2.0, 2.0), (0.25, 0.0, 0.0)))
    spec = RunSpec(
        kind="sysid_step", profile=profile, on_blocks=True, realtime=False, out=tmp_path / "s.mcap"
    )
    result = run_in_process(load_config(), spec)
    assert result.state is RunState.DONE and result.summary["ticks"] == 400  # the profile's 1 s
    ticks = open_log(tmp_path / "s.mcap").ticks()
    t = ticks["t_ns"] * 1e-9
    np.testing.assert_allclose(ticks["volts_applied"], [profile.volts_at(x) for x in t])
    np.testing.assert_allclose(ticks["volts_cmd"], ticks["volts_applied"])
    assert np.all(ticks["status"] & 16)  # StatusFlags.ON_BLOCKS
    # the observer still runs, and the cart (lifted: the drive spins free) moved under the step
    assert np.ptp(ticks["x_m"]) > 0.01 and np.ptp(ticks["x_hat_m"]) > 0.01
    assert result.summary["rms_tracking_error_m"] is None


def test_voltage_profile() -> None:
    p = VoltageProfile.from_segments([(1.0, 0.0, 0.0), (2.0, 1.0, 3.0), (0.5, -2.0, -2.0)])
    assert p.duration_s == 3.5
    assert p.volts_at(-0.1) == 0.0 and p.volts_at(0.5) == 0.0
    assert p.volts_at(1.0) == 1.0 and p.volts_at(2.0) == pytest.approx(2.0)
    assert p.volts_at(3.2) == -2.0 and p.volts_at(3.5) == 0.0
    q = pickle.loads(pickle.dumps(p))
    assert q == p and q.volts_at(2.5) == pytest.approx(2.5)
    with pytest.raises(ConfigError, match="duration"):
        VoltageProfile(((0.0, 1.0, 1.0),))
    with pytest.raises(ConfigError, match="not finite"):
        VoltageProfile(((1.0, float("nan"), 1.0),))


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (RunSpec(duration_s=0.0), "duration_s: 0.0 is not > 0"),
        (RunSpec(duration_s=-3.0), "duration_s"),
        (RunSpec(kind="warp"), "unknown run kind 'warp'"),
        (RunSpec(kind="sysid_step"), "needs a voltage profile"),
        (RunSpec(profile=VoltageProfile(((1.0, 1.0, 1.0),))), "takes no voltage profile"),
        (RunSpec(rate_hz=50000.0), "loop.rate_hz: 50000.0 is not <= 20000"),
        (RunSpec(controller="pid"), "controller.kind"),
        (RunSpec(overrides=["loop.bogus=1"]), "loop.bogus: unknown key"),
        (RunSpec(kind="sysid_step", profile=VoltageProfile(((1.0, 12.0, 12.0),))), "beyond safety.max_volts"),
    ],
)
def test_bad_specs_are_refused_before_anything_moves(spec: RunSpec, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        resolve_run(load_config(), spec)


def test_pacing_choice() -> None:
    from hw.base import Clock

    assert choose_pacing("auto", Clock.SIMULATED, None, "sim") is Pacing.SIMULATED
    assert choose_pacing("auto", Clock.SIMULATED, True, "sim") is Pacing.HOST
    assert choose_pacing("auto", Clock.DAQ, None, "can") is Pacing.DAQ
    with pytest.raises(ConfigError, match="fast runs need a simulated clock"):
        choose_pacing("auto", Clock.HOST, False, "sim")


class SlowControlPipeline:
    """A real pipeline whose control law takes 400 µs of CPU (an expensive law)."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.record = inner.record  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> Any:  # layout, m, observe_state …: the real pipeline's
        return getattr(self.inner, name)

    def reset(self) -> None:
        self.inner.reset()  # type: ignore[attr-defined]

    def observe(self, counts: Any, applied: Any) -> None:
        self.inner.observe(counts, applied)  # type: ignore[attr-defined]

    def control(self, t_s: float) -> list[float]:
        import time

        t_end = time.perf_counter() + 400e-6
        while time.perf_counter() < t_end:
            pass
        v: list[float] = self.inner.control(t_s)  # type: ignore[attr-defined]
        return v


class ArmCountingSim(CartSimBackend):
    arms = 0

    def _arm(self) -> None:
        type(self).arms += 1


def test_impossible_rate_is_refused_before_arming(tmp_path: Path) -> None:
    from labd.assembly import build_pipeline
    from labd.loop import LoopControl, execute_run
    from logs.ring import TickRing

    cfg = load_config(overrides=THESIS)
    run = resolve_run(cfg, RunSpec(duration_s=1.0, rate_hz=5000.0, realtime=True, out=tmp_path / "r.mcap"))
    bk = ArmCountingSim.from_setup(backend_setup(run.config))
    ring = TickRing.create(4096, CART_SCHEMA)
    try:
        with pytest.raises(RunRefused, match=r"5000 Hz is impossible here: the period \(200 µs\) is shorter"):
            execute_run(
                run, bk, ring, LoopControl(), pipeline=SlowControlPipeline(build_pipeline(run.config))
            )
        assert ArmCountingSim.arms == 0 and ring.produced == 0
    finally:
        bk.close()
        ring.close()
        ring.unlink()


def test_rate_above_the_backend_limit_is_refused(tmp_path: Path) -> None:
    class SlowBus(CartSimBackend):
        @property
        def max_rate_hz(self) -> float:
            return 2600.0

    cfg = load_config()
    bk = SlowBus.from_setup(backend_setup(cfg))
    try:
        with pytest.raises(RunRefused, match=r"4000 Hz is above what backend 'sim' can pace \(2600 Hz\)"):
            run_in_process(cfg, RunSpec(duration_s=1.0, rate_hz=4000.0, out=tmp_path / "x.mcap"), backend=bk)
        assert not bk.armed
        assert not (tmp_path / "x.mcap").exists()
    finally:
        bk.close()


def test_unwritable_log_path_is_refused_before_arming(tmp_path: Path) -> None:
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro" / "a-dir.mcap").mkdir()
    with pytest.raises(LogError, match="is a directory"):
        run_in_process(load_config(), RunSpec(duration_s=1.0, out=tmp_path / "ro" / "a-dir.mcap"))
