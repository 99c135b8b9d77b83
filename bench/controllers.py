"""Controller benchmarks: the law comparison under friction and per-tick compute time.

Comparison: DLA (robust default, with and without anti-stiction), the thesis-exact DLA, the appendix's
linear feedback and LQR, at 400 Hz and 5 kHz, 60 s of the lab trajectory, friction on, observer and
encoder quantisation in the loop (``labd.simulate.simulate``). Compute time: median and p99
of one call, measured in a tight loop with ``time.perf_counter_ns`` (noisy on a shared machine).
"""

from __future__ import annotations

import time

import numpy as np

from bench.common import Row
from controllers.base import ControlLayout
from labd.assembly import build_pipeline
from labd.config import LabConfig, load_config
from labd.simulate import simulate
from rigs.cart.dla import CartDla, cart_law_from_config
from rigs.cart.model import CartPendulumModel, CartPendulumParams
from rigs.cart.observer import LuenbergerObserver

AREA = "controllers"


def _cases(cfg: LabConfig) -> list[tuple[str, str, bool, list[str]]]:
    return [
        ("DLA robust + anti-stiction", "dla", True, []),
        ("DLA robust, no anti-stiction", "dla", False, []),
        ("DLA thesis-exact + anti-stiction", "dla", True, ["controller.dla.variant=thesis"]),
        ("linear (appendix) + anti-stiction", "linear", True, []),
        ("linear (appendix), no anti-stiction", "linear", False, []),
        ("LQR + anti-stiction", "lqr", True, []),
        ("LQR, no anti-stiction", "lqr", False, []),
    ]


def comparison(cfg: LabConfig, rates: tuple[float, ...] = (400.0, 5000.0)) -> list[Row]:
    rows: list[Row] = []
    poles = ", ".join(f"{p:g}" for p in cfg.observer.poles)
    for rate in rates:
        for label, kind, ff, extra in _cases(cfg):
            res = simulate(cfg, controller=kind, antistiction=ff, rate_hz=rate, overrides=extra)
            status = "ok"
            if res.fault is not None:
                status = f"fault at {res.fault_t_s:.2f} s"
            elif res.diverged:
                status = "diverged"
            rows.append(
                Row(
                    AREA,
                    f"{label} @ {rate:g} Hz",
                    f"{res.rms_error_m * 1e3:.2f} mm RMS",
                    "",
                    f"max|θ| {res.max_abs_theta_rad * 1e3:.1f} mrad, max|V| {res.max_abs_volts:.2f} V, "
                    f"{status}; "
                    f"observer poles {poles}",
                )
            )
    return rows


FAST_POLES = "observer.poles=[-30, -32, -34, -36]"
OFFSETS = [(i / 7, ((3 * i) % 7) / 7 + 0.05) for i in range(7)]


def friction_study(cfg: LabConfig) -> list[Row]:
    """Seven encoder zero offsets, 60 s at 400 Hz each: median/max RMS and failures (docs/thesis.md)."""
    rows = []
    cases = [
        ("DLA robust, poles −30…−36", "dla", [FAST_POLES]),
        ("DLA robust, config poles", "dla", []),
        (
            "DLA thesis-exact, appendix Coriolis",
            "dla",
            ["controller.dla.variant=thesis", "controller.dla.coriolis=appendix"],
        ),
        ("DLA robust, appendix Coriolis", "dla", ["controller.dla.coriolis=appendix"]),
        ("LQR, poles −30…−36", "lqr", [FAST_POLES]),
    ]
    for label, kind, extra in cases:
        rms, fails = [], 0
        for cart_off, pend_off in OFFSETS:
            over = [
                *extra,
                f"sim.encoders.cart_offset_counts={cart_off}",
                f"sim.encoders.pendulum_offset_counts={pend_off}",
            ]
            res = simulate(cfg, controller=kind, antistiction=True, overrides=over)
            if res.diverged:
                fails += 1
            else:
                rms.append(res.rms_error_m * 1e3)
        value = f"{np.median(rms):.2f} mm median" if rms else "all failed"
        note = f"max {max(rms):.2f} mm, {fails}/7 faulted or diverged" if rms else ""
        rows.append(
            Row(
                AREA,
                f"7 offsets: {label} + anti-stiction",
                value,
                "≤ 6 mm, 0 fail" if "−30" in label and kind == "dla" else "",
                note,
            )
        )
    return rows


def limit_cycles(cfg: LabConfig) -> list[Row]:
    """Resting, balancing cart (x_d = 0 after a 0.02 rad offset), friction on: half peak-to-peak of x."""
    rows = []
    for poles_label, extra in (("config poles", []), ("poles −30…−36", [FAST_POLES])):
        for kind in ("dla", "lqr", "linear"):
            over = [*extra, "trajectory.amplitude_m=0", "sim.initial.pendulum_angle_rad=0.02"]
            res = simulate(cfg, controller=kind, antistiction=True, duration_s=40.0, overrides=over)
            late = res.x_m[res.t_s > 20.0]
            half = 0.5 * (late.max() - late.min()) * 1e3
            rows.append(
                Row(
                    AREA,
                    f"resting limit cycle: {kind}, {poles_label}",
                    f"{half:.2f} mm",
                    "",
                    "half peak-to-peak, 20–40 s",
                )
            )
    return rows


def _timing(fn: object, n: int) -> tuple[float, float]:
    call = fn  # a zero-argument callable
    samples = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        call()  # type: ignore[operator]
        samples[i] = clock() - t0
    return float(np.median(samples)) / 1e3, float(np.percentile(samples, 99)) / 1e3


def compute_time(cfg: LabConfig, n: int = 20000) -> list[Row]:
    plant = CartPendulumParams.from_config(cfg.rig.plant)
    rec = [0.0] * ControlLayout(2, 1).size
    fast = CartDla(plant, cfg.controller.dla)
    state = [0.01, 0.002, 0.02, -0.01, 0.012, 0.03, 0.01]
    period = 1.0 / cfg.loop.rate_hz

    def cart() -> None:
        fast.command(state[0], state[1], state[2], state[3], state[4], state[5], state[6], period, rec)

    generic = cart_law_from_config(plant, cfg.controller.dla)
    q = np.array(state[:2])
    dq = np.array(state[2:4])
    spec = (np.array([state[4]]), np.array([state[5]]), np.array([state[6]]))

    def gen() -> None:
        generic.step(q, dq, spec[0], spec[1], spec[2], period)

    obs = LuenbergerObserver(CartPendulumModel(plant), cfg.observer.poles, period)
    obs.update(0.0, 0.0, 0.0)

    def observe() -> None:
        obs.update(0.01, 0.002, 0.05)

    pipe = build_pipeline(cfg)
    k = [0]

    def tick() -> None:
        pipe.observe((200 + (k[0] & 1), 3), (0.05,))
        pipe.control(k[0] * period)
        k[0] += 1

    dcfg = cfg.model_copy(deep=True)
    dcfg.observer.kind = "disturbance-kalman"
    dpipe = build_pipeline(dcfg)
    dobs = dpipe.observer
    dobs.step((0.0, 0.0), (0.0,))

    def observe_d() -> None:
        dobs.step((0.01, 0.002), (0.05,))

    def tick_d() -> None:
        dpipe.observe((200 + (k[0] & 1), 3), (0.05,))
        dpipe.control(k[0] * period)
        k[0] += 1

    rows = []
    for label, fn, count, target in (
        ("cart DLA law (fast)", cart, n, ""),
        ("generic DLA law (numpy)", gen, max(1000, n // 10), ""),
        ("observer update", observe, n, ""),
        ("pipeline observe + control (DLA + observer + ff)", tick, n, "≤ 25 µs median"),
        ("disturbance-kalman observer update (plain floats)", observe_d, n, ""),
        ("pipeline observe + control (DLA + disturbance-kalman + ff)", tick_d, n, "≤ 25 µs median"),
    ):
        med, p99 = _timing(fn, count)
        rows.append(
            Row(AREA, f"compute: {label}", f"{med:.1f} µs median", target, f"p99 {p99:.1f} µs, {count} calls")
        )
    return rows


def run() -> list[Row]:
    cfg = load_config()
    return compute_time(cfg) + comparison(cfg) + friction_study(cfg) + limit_cycles(cfg)
