"""Loop timing: lateness and per-tick work of real-time sim runs (logging on), and fast-mode speed.

Real-time runs go through the rig's own process exactly as the daemon runs them, at 400 Hz, 1 kHz and
5 kHz, with SCHED_FIFO off and on. ``LABD_BENCH_LOOP_S`` shortens the 20 s runs (e.g. for a quick look).
A late tick is one that woke more than half a period after its deadline. "late ticks after a slow
log hand-off" counts late ticks whose previous tick spent more than a quarter period handing its record
to the log ring — the ticks logging could have made late (the target is 0).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import Row
from labd.config import load_config
from labd.loopproc import LoopProcess, run_in_process
from labd.runs import RunSpec
from logs.reader import open_log

RATES_HZ = (400.0, 1000.0, 5000.0)


def _seconds() -> float:
    return float(os.environ.get("LABD_BENCH_LOOP_S", "20"))


def _realtime_rows(rig: LoopProcess, out_dir: Path, rate: float, fifo: bool, seconds: float) -> list[Row]:
    spec = RunSpec(
        duration_s=seconds,
        rate_hz=rate,
        realtime=True,
        out=out_dir / f"rt-{rate:.0f}-{int(fifo)}.mcap",
        overrides=[f"loop.sched_fifo={'true' if fifo else 'false'}"],
        label="bench",
    )
    result = rig.wait(rig.submit(spec), timeout=seconds * 3 + 30)
    s = result.summary
    assert result.log_path is not None
    log = open_log(result.log_path)
    ticks = log.ticks()
    tuning: dict[str, Any] = next(
        (e.payload.get("tuning", {}) for e in log.events() if e.kind == "run_start"), {}
    )
    fifo_got = bool(tuning.get("sched_fifo"))
    period_ns = 1e9 / rate
    late = ticks["lateness_ns"] > period_ns / 2
    slow_log = np.zeros(len(ticks), dtype=bool)
    slow_log[1:] = ticks["log_ns"][1:] > period_ns / 4  # row k carries tick k-1's hand-off time
    late_after_log = int(np.sum(late & slow_log))
    n = len(ticks)
    area = "loop"
    pinned = f"pinned to CPU {tuning['cpu']}" if tuning.get("cpu") is not None else "not pinned"
    tag = f"{rate:.0f} Hz, {pinned}, SCHED_FIFO {'on' if fifo_got else 'off'}"
    note = f"{seconds:g} s real-time sim run, logging on"
    if fifo and not fifo_got:
        note += "; SCHED_FIFO not permitted: " + "; ".join(tuning.get("notes", []))
    lat = ticks["lateness_ns"] / 1000.0
    work = (
        ticks["read_ns"] + ticks["observe_ns"] + ticks["control_ns"] + ticks["write_ns"]
    ) / 1000.0  # this tick's work before its own log hand-off
    target_late = "< 0.1 %" if rate == 5000.0 else ""
    rows = [
        Row(
            area,
            f"lateness p50 / p99 / p99.9 / max ({tag})",
            f"{np.percentile(lat, 50):.1f} / {np.percentile(lat, 99):.1f} / {np.percentile(lat, 99.9):.1f} / "
            f"{lat.max():.0f} µs",
            "",
            note,
        ),
        Row(
            area,
            f"late ticks ({tag})",
            f"{int(late.sum())} of {n} ({100.0 * late.sum() / n:.3f} %)",
            target_late,
            f"ticks_logged {s['ticks_logged']} of {s['ticks']}",
        ),
        Row(
            area,
            f"work per tick p99 ({tag})",
            f"{s['work_p99_us']:.1f} µs",
            "< 100 µs" if rate == 5000.0 else "",
            f"read→write p99 {np.percentile(work, 99):.1f} µs; log hand-off p99 "
            f"{np.percentile(ticks['log_ns'], 99) / 1000:.1f} µs",
        ),
        Row(
            area,
            f"late ticks after a slow log hand-off ({tag})",
            str(late_after_log),
            "0",
            "late ticks whose previous hand-off took > ¼ period",
        ),
    ]
    return rows


def _fast_rows(out_dir: Path) -> list[Row]:
    cfg = load_config()
    rows: list[Row] = []
    seconds = 60.0
    t0 = time.perf_counter()
    result = run_in_process(cfg, RunSpec(duration_s=seconds, realtime=False, out=out_dir / "fast.mcap"))
    wall = time.perf_counter() - t0
    assert result.log_path is not None
    events = open_log(result.log_path).events()
    loop_wall = (events[-1].wall_ns - events[0].wall_ns) * 1e-9
    rows.append(
        Row(
            "loop",
            "fast mode speed, 400 Hz (loop only)",
            f"{seconds / loop_wall:.0f}× real time",
            "≥ 50×",
            f"{seconds:g} s simulated in {loop_wall:.2f} s, every tick logged",
        )
    )
    rows.append(
        Row(
            "loop",
            "fast mode speed, 400 Hz (whole run, in-process)",
            f"{seconds / wall:.0f}× real time",
            "",
            f"{wall:.2f} s including the writer start and finish (what `make run` does)",
        )
    )
    t0 = time.perf_counter()
    with LoopProcess(cfg) as rig:
        t_started = time.perf_counter()
        rig.wait(rig.submit(RunSpec(duration_s=seconds, realtime=False, out=out_dir / "fast-rig.mcap")))
        t_done = time.perf_counter()
    rows.append(
        Row(
            "loop",
            "fast mode speed, 400 Hz (whole run, rig process)",
            f"{seconds / (t_done - t0):.0f}× real time",
            "",
            f"{t_done - t0:.2f} s, of which {t_started - t0:.2f} s starting the loop process; "
            f"run {t_done - t_started:.2f} s",
        )
    )
    return rows


_SPIN_PROBE = """
import time
perf = time.perf_counter_ns
end = perf() + int({seconds} * 1e9)
last = perf()
over_20 = over_100 = 0
worst = 0
while last < end:
    now = perf()
    gap = now - last
    if gap > 20_000:
        over_20 += 1
        if gap > 100_000:
            over_100 += 1
        worst = max(worst, gap)
    last = now
print(over_20, over_100, worst)
"""


def _machine_floor_rows(seconds: float = 3.0) -> list[Row]:
    """What a bare Python spin loop in its own process loses to the machine (interrupts, the host).

    The floor under every real-time figure: at 5 kHz a stall > 100 µs near a deadline is a late tick.
    """
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _SPIN_PROBE.format(seconds=seconds)],
        capture_output=True,
        text=True,
        check=True,
        timeout=seconds + 30,
    ).stdout.split()
    over_20, over_100, worst = (int(v) for v in out)
    return [
        Row(
            "loop",
            "machine floor: stalls of a bare spin loop",
            f"{over_100 / seconds:.0f} /s > 100 µs",
            "",
            f"{over_20 / seconds:.0f} /s > 20 µs, worst {worst / 1000:.0f} µs in {seconds:g} s "
            "(no labd code: what the VM takes)",
        ),
    ]


def run() -> list[Row]:
    seconds = _seconds()
    rows: list[Row] = _machine_floor_rows()
    with tempfile.TemporaryDirectory(prefix="labd-bench-loop-") as tmp:
        out_dir = Path(tmp)
        rows.extend(_fast_rows(out_dir))
        with LoopProcess(load_config()) as rig:
            for fifo in (False, True):
                for rate in RATES_HZ:
                    rows.extend(_realtime_rows(rig, out_dir, rate, fifo, seconds))
            latency = []
            for _ in range(10):
                rid = rig.submit(
                    RunSpec(duration_s=5.0, rate_hz=1000.0, realtime=True, out=out_dir / "estop.mcap")
                )
                time.sleep(0.05)
                lat = rig.estop(wait_s=2.0)
                rig.wait(rid, timeout=10)
                rig.reset()
                if lat is not None:
                    latency.append(lat * 1e6)
            if latency:
                rows.append(
                    Row(
                        "loop",
                        "e-stop latency p50 / max (LoopProcess.estop → 0 V written, 1 kHz)",
                        f"{np.percentile(latency, 50):.0f} / {max(latency):.0f} µs",
                        "",
                        f"{len(latency)} e-stops; SIGUSR1 wakes the loop, no wait for a deadline",
                    )
                )
    return rows
