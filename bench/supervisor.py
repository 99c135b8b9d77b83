"""The runtime-assurance supervisor: its decision's cost per tick on the cart, and an isolated plugin's
round trip through shared memory at 1 kHz (the example plugins must be installed:
``pip install --no-build-isolation --no-deps examples/controllers``)."""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from bench.common import Row
from controllers import registry
from labd.assembly import build_pipeline
from labd.config import load_config

N_CALLS = 20_000
ROUND_TRIP_S = 5.0


def _median_ns(fn: object, args: tuple, n: int) -> float:
    perf = time.perf_counter_ns
    out = []
    for _ in range(n):
        t0 = perf()
        fn(*args)  # type: ignore[operator]
        out.append(perf() - t0)
    return float(statistics.median(out))


def _decision_rows() -> list[Row]:
    cfg = load_config(overrides=['controller.kind="lqr-plugin"', 'supervisor.isolation="none"'])
    pipe = build_pipeline(cfg)
    sup = pipe.supervisor
    args = ([0.05, 0.01], [0.1, -0.05], ([0.04], [0.09], [0.0]), 1 / 400, pipe.record)
    whole = _median_ns(sup.update, args, N_CALLS)
    parts = _median_ns(sup.candidate.update, args, N_CALLS) + _median_ns(sup.fallback.update, args, N_CALLS)
    return [
        Row(
            "supervisor",
            "decision per tick, lab cart (p50)",
            f"{(whole - parts) / 1000:.2f} µs",
            "< 10 µs",
            f"supervised step {whole / 1000:.2f} µs less the candidate's and the fallback's own calls",
        )
    ]


def _round_trip_rows() -> list[Row]:
    cfg = load_config(overrides=['controller.kind="lqr-plugin"', "loop.rate_hz=1000.0"])
    pipe = build_pipeline(cfg)
    iso = pipe.supervisor.candidate
    pipe.start()
    tuned = _tune_like_the_loop()
    try:
        pipe.reset()
        args = ([0.05, 0.01], [0.1, -0.05], ([0.04], [0.09], [0.0]), 1e-3, pipe.record)
        n = int(ROUND_TRIP_S * 1000)
        late = 0
        t0 = time.perf_counter()
        for i in range(n):
            try:
                iso.update(*args)
            except Exception:
                late += 1
            while time.perf_counter() < t0 + (i + 1) * 1e-3:
                pass
        deadline_us = iso.deadline_ns / 1000
        # a call past the deadline counts at the deadline (at least): the percentiles are of every call
        rt = np.concatenate([np.asarray(iso.round_trips_ns, dtype=float) / 1000, np.full(late, deadline_us)])
    finally:
        pipe.close()
        _untune(tuned)
    how = "pinned to the last CPU, SCHED_FIFO" if tuned else "not pinned (SCHED_FIFO refused)"
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    note = (
        f"{ROUND_TRIP_S:g} s at 1 kHz, spin-paced, {how}; {late} of {n} past the {deadline_us:.0f} µs "
        f"deadline (counted at it); load average {load}"
    )
    return [
        Row("supervisor", "isolated plugin round trip p50", f"{np.percentile(rt, 50):.1f} µs", "", note),
        Row(
            "supervisor",
            "isolated plugin round trip p99",
            f"{np.percentile(rt, 99):.1f} µs",
            "< 100 µs",
            note,
        ),
    ]


def _tune_like_the_loop() -> tuple[set[int], int, int] | None:
    """This process as the loop runs in a clock-paced run (loop.cpu and loop.sched_fifo 'auto'): pinned
    to the last CPU with SCHED_FIFO; the plugin's process follows it onto the other core."""
    before = (os.sched_getaffinity(0), os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    try:
        os.sched_setaffinity(0, {max(before[0])})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except OSError:
        os.sched_setaffinity(0, before[0])
        return None
    return before


def _untune(before: tuple[set[int], int, int] | None) -> None:
    if before is not None:
        os.sched_setscheduler(0, before[1], os.sched_param(before[2]))
        os.sched_setaffinity(0, before[0])


def run() -> list[Row]:
    if "lqr-plugin" not in registry.installed_names():
        return [Row("supervisor", "example plugins", "not installed", "", "pip install examples/controllers")]
    return _decision_rows() + _round_trip_rows()
