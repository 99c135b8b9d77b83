"""Study throughput: trials per minute on a local Dask cluster of 1 and 2 workers (the scaling ratio),
the cluster's start-up, and the engine's overhead per trial against the same trials in a plain loop.

Every trial is a whole 5 s simulated run with its MCAP log (the body of ``labd run trajectory``). Each
worker runs one trial first, untimed: the first run in a fresh process pays its imports and the numba
cache load, which a long study pays once per worker.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from bench.common import Row
from labd.config import default_config_path
from labd.studies.engine import TrialCluster
from labd.studies.space import Space
from labd.studies.sweep import run_trials
from labd.studies.trial import Trial, build_trials, run_trial

AREA = "studies"
N_TRIALS = 12
DURATION_S = 5.0


def _trials(logs: Path, n: int, first: int = 0) -> list[Trial]:
    space = Space(grid={"sim.encoders.cart_offset_counts": [i / n for i in range(n)]})
    return build_trials(
        space,
        config_path=default_config_path(),
        logs_dir=logs,
        metrics=["rms_tracking_error_m"],
        duration_s=DURATION_S,
        first_index=first,
    )


def _on_cluster(workers: int, logs: Path) -> tuple[float, float]:
    """(start-up s, timed wall s for N_TRIALS) on a fresh local cluster."""
    t0 = time.perf_counter()
    with TrialCluster(workers) as cluster:
        startup = time.perf_counter() - t0
        rows: list[dict[str, object]] = []
        run_trials(_trials(logs / "warm", workers, 1000), cluster, on_row=rows.append, tag=f"warm{workers}")
        t1 = time.perf_counter()
        run_trials(
            _trials(logs / f"w{workers}", N_TRIALS), cluster, on_row=rows.append, tag=f"bench{workers}"
        )
        wall = time.perf_counter() - t1
    if any(r.get("status") != "ok" for r in rows):
        raise RuntimeError(f"a benchmark trial failed: {[r.get('fault') for r in rows if r.get('fault')]}")
    return startup, wall


def _plain_loop(logs: Path) -> float:
    t0 = time.perf_counter()
    for trial in _trials(logs, N_TRIALS):
        row = run_trial(trial)
        if row["status"] != "ok":
            raise RuntimeError(f"a benchmark trial failed: {row['fault']}")
    return time.perf_counter() - t0


def run() -> list[Row]:
    with tempfile.TemporaryDirectory(prefix="labd-bench-sweeps-") as tmp:
        logs = Path(tmp)
        run_trial(_trials(logs / "warm", 1, 2000)[0])  # this process's imports and numba cache
        load = os.getloadavg()[0]
        # the plain loop before and after the clusters, the faster taken: the machine's load drifts
        loop_a = _plain_loop(logs / "loop-a")
        start1, wall1 = _on_cluster(1, logs)
        start2, wall2 = _on_cluster(2, logs)
        loop_wall = min(loop_a, _plain_loop(logs / "loop-b"))
    per_min = {name: N_TRIALS / w * 60.0 for name, w in (("loop", loop_wall), ("1", wall1), ("2", wall2))}
    overhead_ms = (wall1 - loop_wall) / N_TRIALS * 1e3
    what = f"{N_TRIALS} trials of {DURATION_S:g} s simulated, 400 Hz, MCAP log each; load {load:.1f}"
    return [
        Row(AREA, "plain loop in one process", f"{per_min['loop']:.1f} trials/min", note=what),
        Row(AREA, "Dask local cluster, 1 worker", f"{per_min['1']:.1f} trials/min"),
        Row(AREA, "Dask local cluster, 2 workers", f"{per_min['2']:.1f} trials/min"),
        Row(
            AREA,
            "scaling 2 workers / 1 worker",
            f"{per_min['2'] / per_min['1']:.2f}×",
            "≈ 2× on 2 free cores",
        ),
        Row(AREA, "engine overhead per trial (1 worker vs plain loop)", f"{overhead_ms:.0f} ms"),
        Row(AREA, "local cluster start-up, 1 / 2 workers", f"{start1:.1f} / {start2:.1f} s"),
    ]
