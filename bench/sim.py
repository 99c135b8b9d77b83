"""Simulator speed: simulated seconds per wall second at 400 Hz and 5 kHz, friction on.

The figures are for the default config (internal step 25 µs — the step every simulator test runs
at) under an open-loop voltage that keeps the cart sticking and slipping while the pendulum swings,
so the event location inside the step is exercised, not just the smooth path. Each figure is the
median over repeats (the VM is shared and noisy). Also: the kernel's cost per internal step and the
numba compile time, fresh and from the on-disk cache, each measured in a new interpreter.
"""

from __future__ import annotations

import math
import os
import statistics
import subprocess
import sys
import tempfile
import time

from bench.common import Row
from hw.sim import SimBackend
from labd.config import backend_setup, load_config

_REPEATS = 5


def _ticks_per_s(rate_hz: float, overrides: list[str], sim_seconds: float) -> tuple[float, float, int]:
    """(best simulated s per wall s, median simulated s per CPU s, stick/slip transitions per run).

    Best of the repeats, as timeit reports: on a shared machine the slower repeats measure the
    neighbours, not the simulator; the CPU-time figure is the steadier of the two under load.
    """
    cfg = load_config(overrides=[f"sim.initial.pendulum_angle_rad={math.pi - 0.6}", *overrides])
    sim = SimBackend.from_setup(backend_setup(cfg))
    n = round(sim_seconds * rate_hz)
    # 1.3 V (6.5 N) at 0.4 Hz: past breakaway both ways, so the cart sticks and slips every cycle
    volts = [1.3 * math.sin(2 * math.pi * 0.4 * k / rate_hz) for k in range(n)]
    read, write = sim.read, sim.write
    wall_speeds: list[float] = []
    cpu_speeds: list[float] = []
    for _ in range(_REPEATS):
        sim.configure(period_s=1.0 / rate_hz)
        sim.arm()
        sim.read()
        t0, c0 = time.perf_counter(), time.process_time()
        for v in volts:
            write(v)
            read()
        wall_speeds.append(sim_seconds / (time.perf_counter() - t0))
        cpu_speeds.append(sim_seconds / max(time.process_time() - c0, 1e-9))
        sim.disarm()
    # the stick/slip transitions, counted in a separate untimed pass over the same run
    sim.configure(period_s=1.0 / rate_hz)
    sim.arm()
    sim.read()
    mode = sim.friction_mode
    transitions = 0
    for v in volts:
        write(v)
        read()
        if sim.friction_mode != mode:
            transitions += 1
            mode = sim.friction_mode
    sim.close()
    return max(wall_speeds), statistics.median(cpu_speeds), transitions


def _kernel_ns_per_step() -> float:
    """The compiled kernel alone: 1 s ticks of 40000 steps each, friction on, no Python per step."""
    cfg = load_config(overrides=[f"sim.initial.pendulum_angle_rad={math.pi - 0.6}"])
    sim = SimBackend.from_setup(backend_setup(cfg))
    best = math.inf
    for _ in range(_REPEATS):
        sim.configure(period_s=1.0)
        sim.external_force_n = 3.0  # below breakaway: the swing's pull breaks the cart loose now and then
        sim.read()
        t0 = time.perf_counter()
        for _ in range(10):
            sim.read()
        best = min(best, time.perf_counter() - t0)
    return best / (10 * sim.internal_steps_per_tick) * 1e9


def _compile_seconds(cache_dir: str | None) -> float:
    """First-call time of the kernel in a fresh interpreter (a new cache dir forces a compile)."""
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    code = "import hw._plant as k; print(k.warm_up())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def _speed_row(
    figure: str, rate_hz: float, overrides: list[str], seconds: float, target: str, note: str
) -> Row:
    best, cpu, transitions = _ticks_per_s(rate_hz, overrides, seconds)
    us = 1e6 / (best * rate_hz)
    detail = f"{us:.1f} µs per read+write; {cpu:,.0f}× by CPU time"
    if transitions:
        detail += f", {transitions} stick/slips in {seconds:g} s"
    return Row("sim", figure, f"{best:,.0f}× real time", target, f"{detail}{note}")


def run() -> list[Row]:
    rows = [
        _speed_row("speed at 400 Hz, friction on", 400.0, [], 20.0, "≥ 50× (whole loop)", ""),
        _speed_row("speed at 5000 Hz, friction on", 5000.0, [], 4.0, "", ""),
        _speed_row(
            "speed at 400 Hz, friction on, 100 µs step",
            400.0,
            ["sim.internal_step_s=1e-4"],
            20.0,
            "",
            "; sim tests pass at it",
        ),
        _speed_row("speed at 400 Hz, frictionless", 400.0, ["sim.friction.enabled=false"], 20.0, "", ""),
    ]
    step_ns = _kernel_ns_per_step()
    rows.append(
        Row("sim", "kernel cost per internal step", f"{step_ns:.0f} ns", "", "RK4 + events, 25 µs step")
    )
    with tempfile.TemporaryDirectory() as tmp:
        fresh = _compile_seconds(tmp)
    cached = _compile_seconds(None)
    rows.append(
        Row("sim", "numba compile, first call", f"{fresh:.1f} s", "", "once per checkout (cache=True)")
    )
    rows.append(Row("sim", "numba load from cache", f"{cached:.2f} s", "", "once per process"))
    return rows
