"""The runtime-assurance supervisor: its decision's cost per tick on the cart, and an isolated plugin's
round trip through shared memory at 1 kHz, woken each time and with the default spin, back to back (the
example plugins must be installed: ``pip install --no-build-isolation --no-deps examples/controllers``)."""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from bench.common import Row
from controllers import registry
from controllers.config import SupervisorConfig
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


def _round_trip(spin_us: float) -> dict[str, float]:
    """One 1 kHz stretch of round trips as a real-time run makes them: this process tuned like the loop,
    the plugin's process following it and warmed (``follow_loop``), ``supervisor.spin_us`` as given."""
    cfg = load_config(
        overrides=['controller.kind="lqr-plugin"', "loop.rate_hz=1000.0", f"supervisor.spin_us={spin_us}"]
    )
    pipe = build_pipeline(cfg)
    iso = pipe.supervisor.candidate
    pipe.start()
    tuned = _tune_like_the_loop()
    try:
        pipe.reset()
        pipe.follow_loop()
        args = ([0.05, 0.01], [0.1, -0.05], ([0.04], [0.09], [0.0]), 1e-3, pipe.record)
        n = int(ROUND_TRIP_S * 1000)
        late = held = 0
        perf = time.perf_counter_ns
        held_ns = 3 * iso.deadline_ns // 2
        cpu0 = _cpu_s(iso._proc.pid)
        t0 = time.perf_counter()
        for i in range(n):
            a = perf()
            try:
                iso.update(*args)
            except Exception:
                late += 1
                # a late call returns just after the deadline; one that returns much later says that
                # this process (the loop's stand-in) was itself held off its CPU, whatever the plugin did
                held += perf() - a > held_ns
            while time.perf_counter() < t0 + (i + 1) * 1e-3:
                pass
        cpu = (_cpu_s(iso._proc.pid) - cpu0) / (time.perf_counter() - t0)
        deadline_us = iso.deadline_ns / 1000
        # a call past the deadline counts at the deadline (at least): the percentiles are of every call
        rt = np.concatenate([np.asarray(iso.round_trips_ns, dtype=float) / 1000, np.full(late, deadline_us)])
    finally:
        pipe.close()
        _untune(tuned)
    p50, p99 = np.percentile(rt, [50, 99])
    out = {"p50": p50, "p99": p99, "max": float(rt.max()), "late": late, "held": held, "n": n, "cpu": cpu}
    return {**out, "deadline": deadline_us, "tuned": tuned is not None}


def _round_trip_rows() -> list[Row]:
    """Waiting to be woken (spin_us = 0) and the default spin, back to back under the same load."""
    spin_us = float(SupervisorConfig().spin_us)
    blocked, spun = _round_trip(0.0), _round_trip(spin_us)
    how = "pinned to the last CPU, SCHED_FIFO" if spun["tuned"] else "not pinned (SCHED_FIFO refused)"
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())

    def note(r: dict[str, float], what: str) -> str:
        return (
            f"{what}; max {r['max']:.0f} µs; {r['late']:.0f} of {r['n']:.0f} past the {r['deadline']:.0f} µs "
            f"deadline (counted at it), {r['held']:.0f} with the loop itself held off its CPU; the "
            f"plugin's process used {100 * r['cpu']:.0f} % of a CPU"
        )

    waits = note(blocked, "spin_us = 0 (always woken through the pipe)")
    spins = note(spun, f"spin_us = {spin_us:g} (the default)")
    common = (
        f"{ROUND_TRIP_S:g} s each at 1 kHz, spin-paced (as the loop is at 1 kHz), {how}; load average {load}"
    )
    return [
        Row("supervisor", "isolated round trip p50, woken", f"{blocked['p50']:.1f} µs", "", waits),
        Row("supervisor", "isolated round trip p99, woken", f"{blocked['p99']:.1f} µs", "", common),
        Row("supervisor", "isolated round trip p50", f"{spun['p50']:.1f} µs", "", spins),
        Row("supervisor", "isolated round trip p99", f"{spun['p99']:.1f} µs", "< 100 µs", common),
    ]


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used, from /proc."""
    with open(f"/proc/{pid}/stat", "rb") as f:
        fields = f.read().rsplit(b")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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
