"""Run catalogue figures: a filtered page of ``GET /runs`` out of 100 000 runs, straight from SQLite.

The catalogue (``labd.state.catalogue``) of a temporary state database is filled with 100 000
synthetic runs (8 users, 3 rigs, 3 controllers, statuses and labels spread like a busy lab's, a
summary of 12 numbers each, the run as the API shows it ~1 KB), then each query is timed
``REPEATS`` times (p99 of that many is a figure, not the slowest one). The target is the issue's: under
50 ms for a filtered page. Each row notes the machine's 1-minute load average when it was measured, and
the start-up check of the full file (``quick_check``, labd.state.recovery) is timed too.
"""

from __future__ import annotations

import os
import random
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import Row
from labd.state.catalogue import CURSOR, Catalogue, CatalogueEntry, RunFilter
from labd.state.db import Database

AREA = "catalogue"
RUNS = 100_000
REPEATS = 300
USERS = [f"user{i}" for i in range(8)]
RIGS = ["lab-cart", "ball-beam", "rolling-wheel"]
CONTROLLERS = ["dla", "lqr", "linear"]
METRICS = [
    "rms_tracking_error_m", "max_tracking_error_m", "rms_theta_rad", "max_abs_theta_rad", "rms_volts",
    "max_abs_volts", "ticks", "ticks_logged", "late_ticks", "lateness_p99_us", "duration_s", "energy_j",
]  # fmt: skip


def _entries(rng: random.Random) -> list[CatalogueEntry]:
    t0 = time.time() - RUNS * 600.0
    out = []
    for i in range(RUNS):
        status = rng.choices(["done", "failed", "aborted"], [0.85, 0.1, 0.05])[0]
        metrics = {name: rng.random() for name in METRICS}
        run_id = f"2026{i:08d}-trajectory-{i % 65536:04x}"
        label = f"{rng.choice(['night', 'course', 'sysid', 'tune'])}-{rng.randrange(1000)}"
        doc: dict[str, Any] = {
            "run_id": run_id, "kind": "trajectory", "state": status, "created_at": t0 + i * 600.0,
            "ended_at": t0 + i * 600.0 + 20.0, "duration_s": 20.0, "rate_hz": 1000.0,
            "log_available": True, "log_state": "complete", "error": None, "summary": metrics,
            "request": {"kind": "trajectory", "label": label}, "analysis": None,
            "analysis_pending": False, "started_by": rng.choice(USERS),
        }  # fmt: skip
        out.append(
            CatalogueEntry(
                run_id=run_id, rig=rng.choice(RIGS), kind="trajectory", controller=rng.choice(CONTROLLERS),
                started_by=doc["started_by"], label=label, started_at=doc["created_at"],
                ended_at=doc["ended_at"], status=status, log_state="complete", metrics=metrics, doc=doc,
            )
        )  # fmt: skip
    return out


def _time(catalogue: Catalogue, wanted: RunFilter) -> tuple[float, float, int]:
    times = []
    n = 0
    for _ in range(REPEATS):
        t = time.perf_counter()
        n = len(catalogue.query(wanted))
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3, float(np.percentile(times, 99)) * 1e3, n


def run() -> list[Row]:
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as d:
        db = Database.open(Path(d))
        try:
            catalogue = Catalogue(db)
            t = time.perf_counter()
            catalogue.upsert(_entries(random.Random(0)))
            fill_s = time.perf_counter() - t
            size_mib = sum(p.stat().st_size for p in Path(d).iterdir()) / 2**20
            rows.append(
                Row(
                    AREA,
                    f"index {RUNS:,} runs (one transaction)",
                    f"{fill_s:.1f} s",
                    "",
                    f"{size_mib:.0f} MiB: database and WAL",
                )
            )
            cases = [
                ("newest page, no filter", RunFilter(limit=50)),
                ("user + status, newest first", RunFilter(user="user3", status="done", limit=50)),
                ("rig + controller + time range", RunFilter(
                    rig="ball-beam", controller="lqr", since=time.time() - RUNS * 300.0, limit=50)),
                ("label text", RunFilter(label="night-12", limit=50)),
                ("controller, sorted by rms tracking error", RunFilter(
                    controller="dla", sort="rms_tracking_error_m", descending=False, limit=50)),
                ("user, sorted by a metric, page 20", RunFilter(
                    user="user5", sort="max_abs_volts", limit=50, offset=950)),
            ]  # fmt: skip
            deep = RunFilter(user="user5", sort="max_abs_volts", limit=50, offset=900)
            cases.append(
                (
                    "user, sorted by a metric, page 20 by after",
                    RunFilter(
                        user="user5",
                        sort="max_abs_volts",
                        limit=50,
                        after=int(catalogue.query(deep)[-1][CURSOR]),
                    ),
                )
            )
            for name, wanted in cases:
                med, p99, n = _time(catalogue, wanted)
                rows.append(
                    Row(
                        AREA,
                        f"GET /runs page: {name}",
                        f"{med:.1f} ms",
                        "< 50 ms",
                        f"p99 {p99:.1f} ms, {n} runs, of {RUNS:,}; load {os.getloadavg()[0]:.1f}",
                    )
                )
            t = time.perf_counter()
            damage = db.check()
            took = time.perf_counter() - t
            rows.append(
                Row(
                    AREA,
                    "start-up check of the file (quick_check)",
                    f"{took:.1f} s",
                    "",
                    "sound" if not damage else f"damaged: {damage[0]}",
                )
            )
        finally:
            db.close()
    return rows
