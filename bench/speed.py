"""The "speed" table: every shipped rig's tick against its targets, and 5 kHz against the machine's floor.

Rows, each against its target:

- work per tick p50 / p99 of a fast run of each shipped rig with its shipped default (the run's own
  summary: read, observer, law, safety, write and the log hand-off), target ≤ 30 / ≤ 80 µs;
- replay ``--rerun`` of that run's log, ticks/s, target ≥ 100 k;
- the same two rows with each rig on its sensors (``sim.exact_states = false``): the shipped observer
  (the extended Kalman filter, the Luenberger or the disturbance observer) is then part of every tick;
- a 240 s fast run of the shipped lab cart, loop wall time, this tree against the previous revision
  (``LABD_BENCH_BASELINE``, default c36f5ce, exported as bench/baseline.py does) in the same bench run,
  target no slower;
- a 10 s real-time run at 5 kHz of each shipped rig, logging on, late ticks against a bare C loop to
  the same deadlines, paced as labd paces (bench/floor.c, compiled with the system ``cc`` into a
  temporary directory now), run just before and just after it, target ≤ 1.5× the floor's;
- each shipped rig's fast run, first tick (the whole command of a 4-tick run, numba's cache warm),
  target < 1 s (bench/startup.py measures it).

``LABD_BENCH_SPEED_S`` sets the fast runs' length (default 20 s), ``LABD_BENCH_RT_S`` the real-time
runs' (default 10 s). Timings on a shared machine are noisy: read the ratios, measured in one run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.baseline import BASELINE, REPO, _export
from bench.common import Row
from bench.startup import first_tick_rows
from labd.config import load_config
from labd.loopproc import LoopProcess, run_in_process
from labd.replay import rerun
from labd.runs import RunSpec
from logs.reader import open_log

RIGS = ("lab-cart", "chapter3-cart", "ball-beam", "rolling-wheel")
AREA = "speed"

# a 240 s fast run of the lab cart, loop wall time from the log's events; runs against either revision
_CART_PROBE = r"""
import json, sys
from pathlib import Path
from labd.config import load_config
try:
    from labd.loopproc import run_in_process
except ImportError:  # the previous revision's name for the loop's process
    from labd.rig import run_in_process
from labd.runs import RunSpec
from logs.reader import open_log
out = Path(sys.argv[1]) / "cart240.mcap"
cfg = load_config(str(Path(sys.argv[2]) / "configs" / "lab-cart.toml"))
run_in_process(cfg, RunSpec(duration_s=240.0, realtime=False, out=out))
events = open_log(out).events()
print(json.dumps({"loop_wall_s": (events[-1].wall_ns - events[0].wall_ns) * 1e-9}))
"""


def _seconds(var: str, default: float) -> float:
    return float(os.environ.get(var, str(default)))


def _config(rig: str) -> Path:
    return REPO / "configs" / f"{rig}.toml"


def _fast_rows(rig: str, out_dir: Path, seconds: float, sensors: bool = False) -> list[Row]:
    cfg = load_config(str(_config(rig)), overrides=["sim.exact_states=false"] if sensors else [])
    name = f"{rig} on its sensors" if sensors else rig
    out = out_dir / f"{rig}{'-sensors' if sensors else ''}.mcap"
    res = run_in_process(cfg, RunSpec(duration_s=seconds, realtime=False, out=out))
    s = res.summary
    p50, p99 = float(s["work_p50_us"]), float(s["work_p99_us"])
    ok = "met" if p50 <= 30.0 and p99 <= 80.0 else "NOT met"
    rows = [
        Row(AREA, f"{name}: work per tick p50 / p99 (fast mode)", f"{p50:.1f} / {p99:.1f} µs",
            "≤ 30 / ≤ 80 µs",
            f"{ok}; {seconds:g} s at {s['rate_hz']:g} Hz, shipped default, {s['ticks']} ticks"),
    ]  # fmt: skip
    assert res.log_path is not None
    rr = rerun(open_log(res.log_path))
    rows.append(
        Row(AREA, f"{name}: replay --rerun", f"{rr.ticks_per_s:,.0f} ticks/s", "≥ 100,000 ticks/s",
            f"{'met' if rr.ticks_per_s >= 1e5 else 'NOT met'}; {rr.ticks} ticks, bit-exact={rr.exact}")
    )  # fmt: skip
    return rows


def _cart_probe(tree: Path, scratch: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, "-c", _CART_PROBE, str(scratch), str(tree)],
        capture_output=True, text=True, env=env, cwd=scratch, timeout=3600, check=False,
    )  # fmt: skip
    if out.returncode != 0:
        raise RuntimeError(f"cart probe failed in {tree}: {out.stderr.strip().splitlines()[-1:]}")
    return float(json.loads(out.stdout.strip().splitlines()[-1])["loop_wall_s"])


def _cart_rows(tmp: Path) -> list[Row]:
    old = tmp / "old"
    old.mkdir()
    if not _export(BASELINE, old):
        return [Row(AREA, "lab-cart: 240 s fast run", "not available", "", f"git archive {BASELINE} failed")]
    walls: dict[str, float] = {}
    for side, tree in (("old", old), ("new", REPO)):
        scratch = tmp / f"cart-{side}"
        scratch.mkdir()
        walls[side] = _cart_probe(tree, scratch)
    ratio = walls["new"] / walls["old"]
    return [
        Row(AREA, "lab-cart: 240 s fast run, loop wall time", f"{walls['new']:.2f} s vs {walls['old']:.2f} s",
            f"≤ {BASELINE}'s",
            f"{'met' if ratio <= 1.0 else 'NOT met'}; this tree / {BASELINE} = {ratio:.2f}")
    ]  # fmt: skip


def _floor(tmp: Path, seconds: float) -> dict[str, float] | None:
    """The bare C loop at 5 kHz on the loop's CPU, SCHED_FIFO where permitted; None without a cc."""
    cc = shutil.which("cc")
    if cc is None:
        return None
    exe = tmp / "floor"
    subprocess.run([cc, "-O2", "-o", str(exe), str(Path(__file__).with_name("floor.c"))], check=True)
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[-1] if len(cpus) >= 2 else -1  # where labd's "auto" pins its loop
    out = subprocess.run(
        [str(exe), "5000", f"{seconds:g}", str(cpu), "1", "1000"], capture_output=True, text=True, check=True
    )
    result: dict[str, float] = json.loads(out.stdout)
    return result


def _rt_rows(tmp: Path, seconds: float) -> list[Row]:
    """Each rig's 5 kHz run between two runs of the C loop (the floor is their mean, so a load that
    drifts during the bench weighs on both sides alike)."""
    rows: list[Row] = []
    for rig in RIGS:
        before = _floor(tmp, seconds)
        cfg = load_config(str(_config(rig)))
        with LoopProcess(cfg) as proc:
            spec = RunSpec(duration_s=seconds, rate_hz=5000.0, realtime=True, out=tmp / f"rt-{rig}.mcap")
            s = proc.wait(proc.submit(spec), timeout=seconds * 3 + 60).summary
        after = _floor(tmp, seconds)
        late, ticks = int(s["late_ticks"]), int(s["ticks"])
        logged = f"ticks logged {s['ticks_logged']} of {ticks}"
        if before is None or after is None:
            rows.append(Row(AREA, f"{rig}: 5 kHz real time, late ticks", f"{late} of {ticks}", "≤ 1.5× floor",
                            f"no C compiler: floor not measured; {logged}"))  # fmt: skip
            continue
        f_late = (before["late_ticks"] + after["late_ticks"]) / 2
        f_max = max(before["lateness_max_us"], after["lateness_max_us"])
        ok = late <= 1.5 * f_late
        rows.append(
            Row(AREA, f"{rig}: 5 kHz real time, late ticks (labd / bare C loop)",
                f"{late} / {f_late:g} of {ticks}", "≤ 1.5× the C loop's",
                f"{'met' if ok else 'NOT met'}; {seconds:g} s, logging on, {logged}; worst lateness "
                f"{s['lateness_max_us'] / 1000:.1f} / {f_max / 1000:.1f} ms; C loop (mean of the runs "
                f"before and after) SCHED_FIFO {'on' if before['fifo'] else 'off'}, CPU {before['cpu']:.0f}")
        )  # fmt: skip
    return rows


def run() -> list[Row]:
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="labd-speed-") as name:
        tmp = Path(name)
        fast_s = _seconds("LABD_BENCH_SPEED_S", 20.0)
        for rig in RIGS:
            rows.extend(_fast_rows(rig, tmp, fast_s))
        for rig in RIGS:
            rows.extend(_fast_rows(rig, tmp, fast_s, sensors=True))
        rows.extend(_cart_rows(tmp))
        rows.extend(_rt_rows(tmp, _seconds("LABD_BENCH_RT_S", 10.0)))
    rows.extend(first_tick_rows(AREA, {rig: _config(rig) for rig in RIGS}))
    return rows
