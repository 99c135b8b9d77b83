"""How long ``labd`` takes to start: ``labd --help``, ``labd rigs`` and a fast run's first tick.

Each command runs in a fresh interpreter, as a user types it. Wall time is the figure the targets are
about; the CPU time of the child (user + system) is printed beside it because it hardly depends on what
else the machine is doing, so a loaded machine still shows whether the start-up itself got heavier.
A fast run of 4 ticks stands for its first tick: its whole command (start, config, pipeline, compiled
kernels from numba's cache, log, summary) is an upper bound on the time to the first tick. Its first run
(untimed) fills numba's cache and labd's memo (labd.core.memo: the DLA check's verdict, the wheel's path
table), as the install or a lab's first run would.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import Row

#: each command's repeats (the median is reported)
REPEATS = int(os.environ.get("LABD_BENCH_STARTUP_REPEATS", "7"))


def _labd() -> list[str]:
    """The installed ``labd`` script next to this interpreter (what a user runs), else ``-m labd.cli``."""
    script = Path(sys.executable).with_name("labd")
    return [str(script)] if script.exists() else [sys.executable, "-m", "labd.cli"]


def _time(argv: list[str], cwd: str) -> tuple[float, float]:
    """(wall s, child CPU s) of one run of ``argv``; a failing command fails the bench."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.stderr:
        proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: {err.strip()[-500:]}")
    return wall, usage.ru_utime + usage.ru_stime


def _measure(argv: list[str], cwd: str) -> tuple[float, float]:
    runs = [_time(argv, cwd) for _ in range(REPEATS)]
    return statistics.median(w for w, _ in runs), statistics.median(c for _, c in runs)


def _row(figure: str, argv: list[str], cwd: str, target_s: float) -> Row:
    wall, cpu = _measure(argv, cwd)
    return Row(
        "startup",
        figure,
        f"{wall:.3f} s",
        f"< {target_s:g} s",
        f"CPU {cpu:.3f} s; median of {REPEATS}",
    )


def _fast(labd: list[str], config: Path | None = None) -> list[str]:
    """A fast run of 4 ticks (the shipped default config, or ``config``)."""
    cfg = ["--config", str(config)] if config is not None else []
    return [*labd, "run", "trajectory", *cfg, "--fast", "--duration", "0.01", "--json", "--out", "r.mcap"]


def first_tick_rows(area: str, configs: dict[str, Path]) -> list[Row]:
    """Per named config: a fast run's first tick (its whole 4-tick run) with a warm cache, < 1 s."""
    labd = _labd()
    rows = []
    with tempfile.TemporaryDirectory(prefix="labd-bench-startup-") as cwd:
        for name, config in configs.items():
            fast = _fast(labd, config)
            _time(fast, cwd)  # fills numba's cache and labd's memo, as the install or a first run would
            wall, cpu = _measure(fast, cwd)
            ok = "met" if wall < 1.0 else "NOT met"
            figure = f"{name}: fast run, first tick (whole 4-tick run)"
            note = f"{ok}; CPU {cpu:.3f} s; median of {REPEATS}, numba's cache warm"
            rows.append(Row(area, figure, f"{wall:.3f} s", "< 1 s", note))
    return rows


def run() -> list[Row]:
    labd = _labd()
    with tempfile.TemporaryDirectory(prefix="labd-bench-startup-") as cwd:
        # a first fast run fills numba's cache and labd's memo (as the install or a first run would)
        fast = _fast(labd)
        _time(fast, cwd)
        return [
            _row("labd --help", [*labd, "--help"], cwd, 0.3),
            _row("labd rigs", [*labd, "rigs"], cwd, 0.5),
            _row("fast run, first tick (whole 4-tick run)", fast, cwd, 1.0),
        ]
