"""Tracking on the friction cart: each law over the encoder grid offsets, and the robustness rows.

Every row is the lab-cart config, friction on, observer in the loop, 400 Hz, 60 s of
x_d = 0.2(1 − cos 0.25t), run in the fast (simulated-clock) mode over ``LABD_BENCH_OFFSETS`` (default 7)
encoder grid offsets, two processes at a time. Rows: the DLA with the thesis's constants, LQR, the
appendix's linear feedback, the tuned DLA without and with integral action (and the shipped default,
which adds what else it selects), then the shipped default at rest (the limit cycle, from a small
offset and after a 0.1 m move), with the simulator's friction ±20 % off the compensator's, and with
±20 % pendulum mass in the controller's model. Targets are docs/tuning.md's.
"""

from __future__ import annotations

import math
import os
import statistics
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

from bench.common import Row

DURATION_S = float(os.environ.get("LABD_BENCH_TRACKING_S", "60"))
WORKERS = int(os.environ.get("LABD_BENCH_WORKERS", "2"))

#: the rows' settings (the shipped default is lab-cart.toml as it is)
LUENBERGER = ("observer.kind=luenberger",)  # the law rows' common observer (the lab cart's poles)
THESIS = ("controller.dla.constants=thesis", *LUENBERGER)
TUNED = ("controller.dla.integral_gain_per_s=0.0", *LUENBERGER)  # the shipped set, no integral action
#: at rest from a small offset (5 mm, 10 mrad): what the encoders' quantisation leaves it doing
REST = (
    "trajectory.amplitude_m=0.0",
    "sim.initial.cart_position_m=0.005",
    "sim.initial.pendulum_angle_rad=0.01",
)
#: a 0.1 m smooth step in 2 s, then x_d stands still: the limit cycle and the offset a move leaves
MOVE = (
    "trajectory.kind=smooth_step",
    "trajectory.start_m=0.0",
    "trajectory.target_m=0.1",
    "trajectory.move_s=2.0",
)
SHIPPED = "DLA, tuned + integral + disturbance observer (shipped default)"
FRICTION = ("coulomb_pos_n", "coulomb_neg_n", "static_pos_n", "static_neg_n")


def offsets(count: int | None = None) -> list[tuple[float, float]]:
    """(cart, pendulum) grid offsets in counts: k/N on the cart, 2k/N (mod 1) on the pendulum."""
    k_max = count if count is not None else int(os.environ.get("LABD_BENCH_OFFSETS", "7"))
    return [(k / k_max, (2 * k % k_max) / k_max) for k in range(k_max)]


@dataclass(frozen=True)
class Outcome:
    rms_m: float
    peak_v: float
    failed: bool
    rest_half_pp_m: float  # half the peak-to-peak cart excursion over the run's second half
    rest_offset_m: float  # the mean of x − x_d over the run's second half


def one_run(overrides: Sequence[str], offset: tuple[float, float], duration_s: float) -> Outcome:
    """One simulated run of lab-cart.toml with ``overrides`` at an encoder grid offset."""
    import numpy as np

    from labd.config import load_config
    from labd.core.errors import ConfigError
    from labd.simulate import simulate

    items = [
        *overrides,
        f"sim.encoders.cart_offset_counts={offset[0]!r}",
        f"sim.encoders.pendulum_offset_counts={offset[1]!r}",
    ]
    try:
        cfg = load_config(None, items)
    except ConfigError:  # refused (e.g. an unstable linearised loop): a failure of that row
        return Outcome(math.nan, math.nan, True, math.nan, math.nan)
    res = simulate(cfg, duration_s=duration_s)
    half = len(res.x_m) // 2
    x = res.x_m[half:]
    half_pp = float(0.5 * (np.max(x) - np.min(x))) if len(x) else math.nan
    mean_error = float(np.mean(res.tracking_error_m[half:])) if len(x) else math.nan
    rms = res.summary["rms_error_m"]
    failed = res.diverged or not math.isfinite(rms)
    return Outcome(rms, res.summary["max_abs_volts"], failed, half_pp, mean_error)


def run_many(
    jobs: Sequence[tuple[str, Sequence[str]]], grid: Sequence[tuple[float, float]], duration_s: float
) -> dict[str, list[Outcome]]:
    """Every (label, overrides) at every offset, ``WORKERS`` processes at a time."""
    out: dict[str, list[Outcome]] = {label: [] for label, _ in jobs}
    with ProcessPoolExecutor(max_workers=WORKERS, mp_context=get_context("spawn")) as pool:
        futures = [
            (label, pool.submit(one_run, list(items), off, duration_s))
            for label, items in jobs
            for off in grid
        ]
        for label, fut in futures:
            out[label].append(fut.result())
    return out


def stats(outcomes: Sequence[Outcome]) -> tuple[float, float, int, float]:
    """(median RMS, max RMS, failures, peak volts); failed runs count as failures, not in the RMS."""
    good = [o.rms_m for o in outcomes if not o.failed]
    fails = sum(o.failed for o in outcomes)
    med = statistics.median(good) if good else math.nan
    peaks = [o.peak_v for o in outcomes if math.isfinite(o.peak_v)]
    return med, max(good) if good else math.nan, fails, max(peaks, default=math.nan)


def friction_scaled(factor: float) -> list[str]:
    """The simulator's friction × factor (the compensator keeps the config's antistiction values)."""
    from labd.config import load_config

    f = load_config().sim.friction
    return [f"sim.friction.{k}={getattr(f, k) * factor!r}" for k in FRICTION]


def mass_scaled(factor: float) -> list[str]:
    """The controller's pendulum mass × factor (the simulated plant keeps the true one)."""
    from labd.config import load_config

    m = load_config().rig.plant.pendulum_mass_kg
    return [f"rig.plant.pendulum_mass_kg={m * factor!r}"]


def laws() -> list[tuple[str, list[str]]]:
    return [
        ("DLA, thesis constants (Table 5.2)", list(THESIS)),
        ("LQR", ["controller.kind=lqr", *LUENBERGER]),
        ("linear (appendix gains)", ["controller.kind=linear", *LUENBERGER]),
        ("DLA, tuned constants", list(TUNED)),
        ("DLA, tuned + integral", list(LUENBERGER)),
        (SHIPPED, []),
    ]


def run() -> list[Row]:
    area = "tracking"
    grid = offsets()
    n = len(grid)
    dur = DURATION_S
    jobs = [
        *laws(),
        ("rest", list(REST)),
        ("move", list(MOVE)),
        ("friction -20 %", friction_scaled(0.8)),
        ("friction +20 %", friction_scaled(1.2)),
        ("mass -20 %", mass_scaled(0.8)),
        ("mass +20 %", mass_scaled(1.2)),
    ]
    got = run_many(jobs, grid, dur)
    rows: list[Row] = []
    where = f"{n} encoder offsets, {dur:g} s, 400 Hz, friction on, Luenberger poles −30…−36 unless named"
    for label, _ in laws():
        med, worst, fails, peak = stats(got[label])
        shipped = label == SHIPPED
        rows.append(
            Row(
                area,
                f"RMS median / max, {label}",
                f"{med * 1e3:.2f} / {worst * 1e3:.2f} mm, {fails} failed, peak {peak:.2f} V",
                "≤ 1 / ≤ 1.5 mm, 0 failed" if shipped else "",
                where,
            )
        )
    nominal = stats(got[SHIPPED])[0]
    rest = got["rest"]
    rows.append(
        Row(
            area,
            "resting limit cycle, worst offset (half peak-to-peak)",
            f"{max(o.rest_half_pp_m for o in rest) * 1e3:.2f} mm",
            "≤ 2 mm",
            f"shipped default, x_d = 0 from 5 mm and 10 mrad off, second half of {dur:g} s",
        )
    )
    move = got["move"]
    rows.append(
        Row(
            area,
            "at rest after a 0.1 m move: limit cycle / offset, worst offset",
            f"{max(o.rest_half_pp_m for o in move) * 1e3:.2f} mm / "
            f"{max(abs(o.rest_offset_m) for o in move) * 1e3:.2f} mm"
            f"{'' if not any(o.failed for o in move) else ', failed'}",
            "≤ 2 mm / —",
            f"shipped default, 2 s smooth step, half peak-to-peak and mean x − x_d, second half of {dur:g} s",
        )
    )
    for label in ("friction -20 %", "friction +20 %"):
        med, worst, fails, _ = stats(got[label])
        rows.append(
            Row(
                area,
                f"simulator friction {label[9:]} off the compensator's",
                f"{med / nominal:.2f}× ({med * 1e3:.2f} mm median, {fails} failed)",
                "≤ 1.5×",
                "shipped default; median RMS against the nominal median",
            )
        )
    for label in ("mass -20 %", "mass +20 %"):
        med, worst, fails, _ = stats(got[label])
        rows.append(
            Row(
                area,
                f"controller's pendulum mass {label[5:]}",
                f"{worst * 1e3:.2f} mm max ({med * 1e3:.2f} median, {fails} failed)",
                "≤ 2 mm",
                "shipped default; the simulated plant keeps the true mass",
            )
        )
    return rows
