"""Logging and replay figures: ring push cost, sustained logger rate, bulk read and rerun speed."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import Row
from labd.assembly import schema_for
from labd.config import load_config
from logs.mcapfile import TickLogFile
from logs.reader import open_log
from logs.ring import TickRing
from logs.writer import start_writer_process

AREA = "logs"
SCHEMA = schema_for(load_config())  # the lab cart's tick layout
TICK_DTYPE, TICK_FIELDS = SCHEMA.dtype, SCHEMA.fields


def _records(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    r = np.zeros(n, dtype=TICK_DTYPE)
    r["t_ns"] = np.arange(n, dtype=np.int64) * 200_000  # 5 kHz
    r["seq"] = np.arange(n)
    t = np.arange(n) * 2e-4
    for i, (name, kind) in enumerate(TICK_FIELDS[2:]):
        if kind == "i8":
            r[name] = rng.integers(0, 3, n)
        else:  # smooth signals with sensor-like noise, as a run has
            r[name] = np.sin(t * (0.3 + 0.1 * i)) + rng.normal(scale=1e-4, size=n)
    return r


def _push_cost(rows: list[list[float | int]]) -> tuple[float, float]:
    ring = TickRing.create(len(rows) + 16, SCHEMA)
    try:
        push = ring.push
        clock = time.perf_counter_ns
        ns = np.empty(len(rows), dtype=np.int64)
        for k, row in enumerate(rows):
            t0 = clock()
            push(row)
            ns[k] = clock() - t0
    finally:
        ring.close()
        ring.unlink()
    return float(np.median(ns)) / 1e3, float(np.percentile(ns, 99)) / 1e3


def _sustained(rows: list[list[float | int]], path: Path) -> float:
    """Ticks/s through ring → writer process → file, the producer pushing as fast as the ring allows."""
    ring = TickRing.create(20000, SCHEMA)
    try:
        writer = start_writer_process(path, ring, metadata={"run_id": "bench"}, config={"log": {}})
        t0 = time.perf_counter()
        for row in rows:
            while ring.backlog >= ring.capacity - 1:
                time.sleep(0.0005)
            ring.push(row)
        result = writer.finish({"status": "bench"})
        dt = time.perf_counter() - t0
    finally:
        ring.close()
        ring.unlink()
    assert result.ticks_logged == len(rows)
    return len(rows) / dt


def _writer_cpu_at(rate_hz: float, seconds: float, rows: list[list[float | int]], path: Path) -> float:
    """The writer process's CPU share (of one core) while a producer hands it ticks at rate_hz."""
    ring = TickRing.create(20000, SCHEMA)
    try:
        writer = start_writer_process(path, ring, metadata={"run_id": "bench"}, config={"log": {}})
        ticks_per_ms = rate_hz / 1000.0
        t0 = time.monotonic()
        cpu0 = _cpu_s(writer.pid)
        k = 0
        while (now := time.monotonic() - t0) < seconds:
            due = int(now * 1000.0 * ticks_per_ms)
            while k < due:
                ring.push(rows[k % len(rows)])
                k += 1
            time.sleep(0.001)
        time.sleep(0.05)
        share = (_cpu_s(writer.pid) - cpu0) / (time.monotonic() - t0)
        writer.finish({"status": "bench"})
    finally:
        ring.close()
        ring.unlink()
    return share


def _cpu_s(pid: int) -> float:
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _encode_in_process(recs: np.ndarray, path: Path) -> float:
    f = TickLogFile(path, SCHEMA)
    t0 = time.perf_counter()
    for i in range(0, len(recs), 50):  # the writer's batch at 5 kHz with a 10 ms poll
        f.add_ticks(recs[i : i + 50])
    f.finish({})
    return len(recs) / (time.perf_counter() - t0)


def _rerun_figures(tmp: Path) -> list[Row]:
    from labd.cli import main as labd_main
    from labd.replay import rerun

    out = tmp / "sim.mcap"
    with contextlib.redirect_stdout(io.StringIO()):
        code = labd_main(["run", "trajectory", "--fast", "--duration", "20", "--out", str(out), "--json"])
    if code != 0:
        return [Row(AREA, "rerun ticks/s", "n/a", note="the sim run failed")]
    log = open_log(out)
    res = rerun(log)
    return [
        Row(
            AREA,
            "rerun ticks/s (DLA, 20 s sim log)",
            f"{res.ticks_per_s:,.0f}",
            note=f"{res.ticks} ticks, bit-exact={res.exact}",
        ),
    ]


def run() -> list[Row]:
    n = 100_000
    recs = _records(n)
    rows = recs.tolist()
    rows_out: list[Row] = []
    med_us, p99_us = _push_cost(rows[:50_000])
    rows_out.append(Row(AREA, "ring push median", f"{med_us:.2f} µs", "≤ 2 µs", f"p99 {p99_us:.2f} µs"))
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rate = _sustained(rows, tmp / "sustained.mcap")
        rows_out.append(
            Row(
                AREA,
                "logger sustained (ring → writer process → file)",
                f"{rate:,.0f} ticks/s",
                "≥ 5,000",
                f"{n} ticks, zstd {Path(tmp / 'sustained.mcap').stat().st_size / n:.0f} B/tick",
            )
        )
        share = _writer_cpu_at(5000.0, 4.0, rows, tmp / "cpu.mcap")
        rows_out.append(
            Row(
                AREA,
                "writer process CPU at 5 kHz",
                f"{share * 100:.1f} % of a core",
                "",
                "zstd + encode + poll every 10 ms, nice 5",
            )
        )
        enc = _encode_in_process(recs, tmp / "enc.mcap")
        rows_out.append(Row(AREA, "MCAP encode + zstd, in process", f"{enc:,.0f} ticks/s"))
        big = tmp / "sustained.mcap"
        rates, cpu_rates = [], []
        for _ in range(3):  # median of three: the machine is shared
            t0, c0 = time.perf_counter(), time.process_time()
            ticks = open_log(big).ticks()
            rates.append(len(ticks) / (time.perf_counter() - t0))
            cpu_rates.append(len(ticks) / max(time.process_time() - c0, 1e-9))
        rows_out.append(
            Row(
                AREA,
                "replay bulk read (open + decode)",
                f"{float(np.median(rates)):,.0f} ticks/s",
                "≥ 200,000",
                f"median of 3 reads of {len(ticks)} ticks; {float(np.median(cpu_rates)):,.0f} per CPU-s",
            )
        )
        rows_out.extend(_rerun_figures(tmp))
    return rows_out
