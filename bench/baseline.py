"""This code against a previous revision, side by side in one run: the loop's fast mode, the pipeline's
per-tick time and the 5 kHz real-time figures.

Like for like, this tree runs the lab cart with the law and observer the previous revision ran (the
thesis's constants, the Luenberger observer: ``SAME_WORK``); the shipped default (tuned constants,
integral action, the disturbance-estimating observer, docs/tuning.md) does more work per tick and is
measured beside it, as a third column.

The previous revision (``LABD_BENCH_BASELINE``, default c36f5ce: the last cart-only labd) is exported
with ``git archive`` into a scratch directory and imported from there (``PYTHONPATH`` comes before the
editable install), with the same interpreter and libraries. Old and new alternate, best of
``LABD_BENCH_REPEATS`` (default 3) each, so a noisy neighbour on the VM hits both alike. A previous
revision that knows this tree's settings (``LABD_BENCH_SAME_SETTINGS=1``: a recent one, to measure a
change to the loop alone) runs with ``SAME_WORK`` too.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.common import Row

BASELINE = os.environ.get("LABD_BENCH_BASELINE", "c36f5ce")
REPO = Path(__file__).resolve().parents[1]
#: this tree's settings that do the previous revision's work per tick (the lab cart before its tuning)
SAME_WORK = [
    "controller.dla.constants=thesis",
    "observer.kind=luenberger",
    "antistiction.standstill_knee_v=0.0",
]

# one measurement in a fresh interpreter; prints one JSON object. It runs against either revision.
_PROBE = r"""
import json, sys, tempfile, time
from pathlib import Path
import numpy as np
from labd.config import load_config
what, out_dir = sys.argv[1], Path(sys.argv[2])
overrides = json.loads(sys.argv[4])
path = str(Path(sys.argv[3]) / "configs" / "lab-cart.toml")
cfg = load_config(path, overrides=overrides) if overrides else load_config(path)
try:
    from labd.loopproc import run_in_process, LoopProcess
except ImportError:  # the previous revision's name for the loop's process
    from labd.rig import run_in_process, RigProcess as LoopProcess
from labd.runs import RunSpec
if what == "fast":
    from logs.reader import open_log
    res = run_in_process(cfg, RunSpec(duration_s=60.0, realtime=False, out=out_dir / "fast.mcap"))
    events = open_log(out_dir / "fast.mcap").events()  # run_start → run_stop: the loop itself
    loop_wall = (events[-1].wall_ns - events[0].wall_ns) * 1e-9
    print(json.dumps({"x_real_time": 60.0 / loop_wall, "ticks": res.summary["ticks"]}))
elif what == "pipeline":
    try:
        from labd.assembly import build_pipeline
        pipe = build_pipeline(cfg)
        def tick(k): pipe.observe((200 + (k & 1), 3), (0.05,)); pipe.control(k / 400)
    except ImportError:
        from controllers.pipeline import ControlPipeline
        pipe = ControlPipeline.from_config(cfg)
        def tick(k): pipe.observe(200 + (k & 1), 3, 0.05); pipe.control(k / 400)
    best = 1e9
    for _ in range(3):
        s = np.empty(20000); c = time.perf_counter_ns
        for i in range(20000):
            t0 = c(); tick(i); s[i] = c() - t0
        best = min(best, float(np.median(s)) / 1e3)
    print(json.dumps({"p50_us": best}))
elif what == "rt5k":
    rig = LoopProcess(cfg).start()
    try:
        spec = RunSpec(duration_s=5.0, rate_hz=5000.0, realtime=True, out=out_dir / "rt.mcap")
        s = rig.wait(rig.submit(spec), timeout=120).summary
    finally:
        rig.close()
    print(json.dumps({"work_p99_us": s["work_p99_us"], "late_ticks": s["late_ticks"], "ticks": s["ticks"]}))
"""


def _export(rev: str, into: Path) -> bool:
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev], capture_output=True, check=False)
    if archive.returncode != 0:
        return False
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return True


def _probe(what: str, tree: Path, scratch: Path, overrides: list[str]) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, what, str(scratch), str(tree), json.dumps(overrides)],
        capture_output=True,
        text=True,
        env=env,
        cwd=scratch,
        timeout=600,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"{what} probe failed in {tree}: {out.stderr.strip().splitlines()[-1:]}")
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def run() -> list[Row]:
    area = "baseline"
    with tempfile.TemporaryDirectory(prefix="labd-baseline-") as tmp:
        old = Path(tmp) / "old"
        old.mkdir()
        if not _export(BASELINE, old):
            return [Row(area, "previous revision", "not available", "", f"git archive {BASELINE} failed")]
        repeats = int(os.environ.get("LABD_BENCH_REPEATS", "3"))
        old_overrides = SAME_WORK if os.environ.get("LABD_BENCH_SAME_SETTINGS") == "1" else []
        rows: list[Row] = []
        for what, key, label, better, target in (
            ("fast", "x_real_time", "loop fast mode, 400 Hz, loop only (× real time)", max, "within 10 %"),
            ("pipeline", "p50_us", "pipeline per tick, median (µs)", min, "within 10 %"),
            ("rt5k", "work_p99_us", "5 kHz real time: work per tick p99 (µs)", min, "within 10 %"),
        ):
            sides: list[tuple[str, Path, list[str]]] = [
                ("old", old, old_overrides),
                ("new", REPO, SAME_WORK),
                ("shipped", REPO, []),
            ]
            got: dict[str, list[float]] = {side: [] for side, _, _ in sides}
            late: dict[str, list[float]] = {side: [] for side, _, _ in sides}
            for _ in range(repeats):
                for side, tree, overrides in sides:
                    scratch = Path(tmp) / f"{what}-{side}"
                    scratch.mkdir(exist_ok=True)
                    r = _probe(what, tree, scratch, overrides)
                    got[side].append(r[key])
                    if "late_ticks" in r:
                        late[side].append(100.0 * r["late_ticks"] / max(1.0, r["ticks"]))
            o, n, shipped = better(got["old"]), better(got["new"]), better(got["shipped"])
            change = 100.0 * (n - o) / o
            note = f"best of {repeats} each, alternating; shipped default {shipped:.2f}"
            if late["new"]:
                note += f"; late ticks {min(late['old']):.2f} % → {min(late['new']):.2f} %"
                note += f" (shipped {min(late['shipped']):.2f} %)"
            rows.append(
                Row(
                    area,
                    label,
                    f"{o:.2f} → {n:.2f} ({change:+.1f} %)",
                    target,
                    f"{BASELINE} → this tree, same work; {note}",
                )
            )
        return rows
