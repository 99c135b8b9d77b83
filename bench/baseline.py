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

``LABD_BENCH_PAIRS=N`` measures a change to the loop instead (a recent ``LABD_BENCH_BASELINE``, both
trees on the shipped lab-cart config): long-lived interpreters per tree (replaced every
``LABD_BENCH_PER_WORKER`` pairs), N pairs of short runs in alternating order (old new, new old, …),
and for each figure the median of the N per-pair ratios new/old with their quartiles: fast mode's
per-tick work p50 and loop wall time (``LABD_BENCH_FAST_S``, default 20 simulated seconds at
400 Hz), and the 5 kHz real-time work p99 and p50 (``LABD_BENCH_RT_S``, default 2 s per run,
through the loop process; under load the p99 is the machine's: its spread says how far to trust
it). A neighbour's burst hits one pair, not one side, and the median of ratios leaves it out.
``LABD_BENCH_BASELINE=HEAD`` on a clean tree measures the method's own bias and spread.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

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


# the paired mode's worker: one interpreter per tree, one short run per line on stdin, one JSON line out
_WORKER = r"""
import json, sys
from pathlib import Path
from labd.config import load_config
from labd.loopproc import run_in_process, LoopProcess
from labd.runs import RunSpec
from logs.reader import open_log
out_dir, fast_s, rt_s = Path(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
cfg = load_config(str(Path(sys.argv[4]) / "configs" / "lab-cart.toml"))
rig = LoopProcess(cfg).start()
try:
    for line in sys.stdin:
        if line.strip() == "fast":
            res = run_in_process(cfg, RunSpec(duration_s=fast_s, realtime=False, out=out_dir / "fast.mcap"))
            events = open_log(out_dir / "fast.mcap").events()
            wall = (events[-1].wall_ns - events[0].wall_ns) * 1e-9
            r = {"work_p50_us": res.summary["work_p50_us"], "wall_s": wall}
        else:
            spec = RunSpec(duration_s=rt_s, rate_hz=5000.0, realtime=True, out=out_dir / "rt.mcap")
            s = rig.wait(rig.submit(spec), timeout=120).summary
            r = {"work_p99_us": s["work_p99_us"], "work_p50_us": s["work_p50_us"]}
        print(json.dumps(r), flush=True)
finally:
    rig.close()
"""


class _Worker:
    """One tree's long-lived interpreter: :meth:`measure` runs one short run there."""

    def __init__(self, tree: Path, scratch: Path, fast_s: float, rt_s: float) -> None:
        scratch.mkdir(exist_ok=True)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _WORKER, str(scratch), str(fast_s), str(rt_s), str(tree)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(tree)},
            cwd=scratch,
        )

    def measure(self, what: str) -> dict[str, float]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(what + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the {what} worker ended (exit {self.proc.wait()})")
        result: dict[str, float] = json.loads(line)
        return result

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(timeout=60)


def _spread(ratios: list[float]) -> str:
    q1, med, q3 = (float(v) for v in np.percentile(ratios, [25, 50, 75]))
    return f"{med:.3f} (quartiles {q1:.3f}–{q3:.3f}, {100 * (med - 1):+.1f} %)"


_LABELS = {
    "work_p50_us": "fast mode, 400 Hz, {fast_s:g} s: work per tick p50 (µs)",
    "wall_s": "fast mode, 400 Hz, {fast_s:g} s: loop wall time (s)",
    "work_p99_us": "5 kHz real time, {rt_s:g} s: work per tick p99 (µs)",
    "rt_work_p50_us": "5 kHz real time, {rt_s:g} s: work per tick p50 (µs)",
}


def paired(pairs: int) -> list[Row]:
    """This tree against ``LABD_BENCH_BASELINE``, ``pairs`` interleaved pairs of short runs of each kind.

    Both trees' interpreters are replaced every ``LABD_BENCH_PER_WORKER`` pairs (default 5), started in
    alternating order: one interpreter can be a percent or more faster than another of the same code
    (its hash seed, its memory layout, where its loop process was placed), and an old-against-old run
    shows that bias when both sides keep one interpreter each."""
    fast_s = float(os.environ.get("LABD_BENCH_FAST_S", "20"))
    rt_s = float(os.environ.get("LABD_BENCH_RT_S", "2"))
    per_worker = max(1, int(os.environ.get("LABD_BENCH_PER_WORKER", "5")))
    got: dict[tuple[str, str], list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="labd-baseline-") as tmp:
        old = Path(tmp) / "old"
        old.mkdir()
        if not _export(BASELINE, old):
            return [Row("baseline", "previous revision", "not available", "", f"git archive {BASELINE}")]
        trees = {"old": old, "new": REPO}
        done = 0
        while done < pairs:
            order = ("old", "new") if (done // per_worker) % 2 == 0 else ("new", "old")
            workers = {side: _Worker(trees[side], Path(tmp) / f"w-{side}", fast_s, rt_s) for side in order}
            try:
                for what in ("fast", "rt5k"):
                    for w in workers.values():
                        w.measure(what)  # warm: imports, compiled kernels, the loop process's first run
                n = min(per_worker, pairs - done)
                for i in range(done, done + n):
                    for what in ("fast", "rt5k"):
                        for side in ("old", "new") if i % 2 == 0 else ("new", "old"):
                            got.setdefault((what, side), []).append(workers[side].measure(what))
                done += n
            finally:
                for w in workers.values():
                    w.close()
    rows: list[Row] = []
    for what, keys in (("fast", ("work_p50_us", "wall_s")), ("rt5k", ("work_p99_us", "work_p50_us"))):
        o_runs, n_runs = got[(what, "old")], got[(what, "new")]
        for key in keys:
            ratios = [n[key] / o[key] for o, n in zip(o_runs, n_runs, strict=True)]
            o_med = statistics.median(r[key] for r in o_runs)
            n_med = statistics.median(r[key] for r in n_runs)
            rows.append(
                Row(
                    "baseline",
                    _LABELS["rt_" + key if what == "rt5k" and key == "work_p50_us" else key].format(
                        fast_s=fast_s, rt_s=rt_s
                    ),
                    f"{o_med:.3f} → {n_med:.3f}",
                    "ratio ≤ 1.03",
                    f"{BASELINE} → this tree: new/old, median of {pairs} pairs (interpreters replaced every "
                    f"{per_worker}) {_spread(ratios)}",
                )
            )
    return rows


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
    pairs = int(os.environ.get("LABD_BENCH_PAIRS", "0"))
    if pairs:
        return paired(pairs)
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
