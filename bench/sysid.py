"""System identification figures: fit time for the four thesis steps, the default series, friction."""

from __future__ import annotations

import time

import numpy as np

from bench.common import Row
from labd.config import load_config
from sysid.design import FrictionTestDesign, StepTestDesign
from sysid.fit import fit_steps
from sysid.friction import fit_friction
from sysid.simdata import acquire_direct

AREA = "sysid"

#: a true plant unlike the config, friction on (the tests' values)
TRUE = [
    "sim.plant.a2_kg=2.35",
    "sim.plant.a3_ns_per_m=7.3",
    "sim.friction.coulomb_pos_n=2.2",
    "sim.friction.coulomb_neg_n=2.7",
    "sim.friction.static_pos_n=3.6",
    "sim.friction.static_neg_n=4.1",
    "params.rig=",
]


def _time(fn: object, repeats: int) -> tuple[float, float]:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.max(ts))


def run() -> list[Row]:
    cfg = load_config(None, TRUE)
    rows: list[Row] = []
    four = acquire_direct(cfg, StepTestDesign((1.0, 2.0, 3.0, 4.0), "forward"))
    fit_steps([four])  # compile / warm the numba integrator
    med, worst = _time(lambda: fit_steps([four]), 7)
    r = fit_steps([four])
    rows.append(
        Row(AREA, "fit time, 4 steps (1-4 V fwd, 400 Hz, 16 s)", f"{med * 1e3:.0f} ms", "< 2 s",
            f"max {worst * 1e3:.0f} ms; A2 err {100 * (r.joint.a2_kg / 2.35 - 1):+.2f} %, "
            f"A3 err {100 * (r.joint.a3_ns_per_m / 7.3 - 1):+.2f} %")
    )  # fmt: skip
    eight = acquire_direct(cfg, StepTestDesign.from_config(cfg.sysid.step))
    med, worst = _time(lambda: fit_steps([eight]), 5)
    r = fit_steps([eight])
    rows.append(
        Row(AREA, "fit time, default series (±1…±4 V, 8 steps)", f"{med * 1e3:.0f} ms", "< 2 s",
            f"Fc+ err {100 * ((r.joint.coulomb_pos_n or 0) / 2.2 - 1):+.1f} %, "
            f"Fc- err {100 * ((r.joint.coulomb_neg_n or 0) / 2.7 - 1):+.1f} %; "
            f"thesis A3 {r.thesis.a3_ns_per_m:.2f} vs true 7.3")
    )  # fmt: skip
    ramps = acquire_direct(cfg, FrictionTestDesign.from_config(cfg.sysid.friction))
    med, worst = _time(lambda: fit_friction([ramps]), 5)
    f = fit_friction([ramps])
    rows.append(
        Row(AREA, "friction fit time (2 ramps, 8 s each way)", f"{med * 1e3:.0f} ms", "< 2 s",
            f"breakaway err {100 * ((f.static_pos_n or 0) / 3.6 - 1):+.1f} / "
            f"{100 * ((f.static_neg_n or 0) / 4.1 - 1):+.1f} %")
    )  # fmt: skip
    return rows
