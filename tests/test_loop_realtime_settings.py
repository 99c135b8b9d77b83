"""The loop's real-time settings (docs/loop.md): on by default where a clock paces the run and the
machine has two or more CPUs; the run's start event says what it got; the process gets them back."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from labd.config import load_config
from labd.core.errors import ConfigError
from labd.loop.pacing import Pacing, loop_cpu, loop_sched_fifo
from labd.loopproc import run_in_process
from labd.runs import RunSpec
from logs.reader import open_log

CPUS = sorted(os.sched_getaffinity(0))


def test_auto_pins_a_clock_paced_loop_to_the_last_cpu_and_never_a_fast_run() -> None:
    cfg = load_config()
    assert (cfg.loop.cpu, cfg.loop.sched_fifo) == ("auto", "auto")
    for pacing in (Pacing.HOST, Pacing.DAQ):
        cpu = loop_cpu("auto", pacing)
        assert cpu == (CPUS[-1] if len(CPUS) >= 2 else None)
        assert loop_sched_fifo("auto", cpu, pacing) is (cpu is not None)
    assert loop_cpu("auto", Pacing.SIMULATED) is None
    assert loop_sched_fifo("auto", None, Pacing.SIMULATED) is False
    assert loop_sched_fifo(True, 0, Pacing.SIMULATED) is False  # a fast run is never real-time
    assert loop_cpu("none", Pacing.HOST) is None and loop_sched_fifo("auto", None, Pacing.HOST) is False
    assert loop_cpu(0, Pacing.SIMULATED) == 0  # a number is the user's choice
    assert loop_sched_fifo(True, None, Pacing.HOST) is True
    assert loop_sched_fifo(False, 1, Pacing.HOST) is False


@pytest.mark.parametrize(
    ("item", "key"),
    [("loop.cpu=-1", "loop.cpu"), ("loop.cpu=first", "loop.cpu"), ("loop.sched_fifo=2", "loop.sched_fifo")],
)
def test_bad_settings_are_refused_naming_the_key(item: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[item])
    assert key in str(err.value) and "\n" not in str(err.value).strip()


def _start_tuning(path: Path) -> dict[str, object]:
    start = next(e for e in open_log(path).events() if e.kind == "run_start")
    tuning = start.payload["tuning"]
    assert isinstance(tuning, dict)
    return tuning


@pytest.mark.realtime
@pytest.mark.skipif(len(CPUS) < 2, reason="the default pins only on a machine with two or more CPUs")
def test_a_clock_paced_run_runs_pinned_and_real_time_and_gives_them_back(tmp_path: Path) -> None:
    """A 1 kHz run paced by the host clock, in this process: pinned to the last CPU with SCHED_FIFO
    (or a note saying why not), and afterwards back on all its CPUs under SCHED_OTHER."""
    cfg = load_config(overrides=["loop.rate_hz=1000"])
    before = os.sched_getaffinity(0)
    run_in_process(cfg, RunSpec(duration_s=0.3, realtime=True, out=tmp_path / "rt.mcap"))
    tuning = _start_tuning(tmp_path / "rt.mcap")
    assert tuning["cpu"] == CPUS[-1]
    notes = " ".join(map(str, tuning["notes"]))  # type: ignore[call-overload]
    assert tuning["sched_fifo"] is True or "SCHED_FIFO not permitted" in notes, tuning
    assert os.sched_getaffinity(0) == before and os.sched_getscheduler(0) == os.SCHED_OTHER
    run_in_process(cfg, RunSpec(duration_s=0.3, realtime=False, out=tmp_path / "fast.mcap"))
    fast = _start_tuning(tmp_path / "fast.mcap")
    assert fast["cpu"] is None and fast["sched_fifo"] is False
    off = load_config(overrides=["loop.rate_hz=1000", "loop.cpu=none", "loop.sched_fifo=false"])
    run_in_process(off, RunSpec(duration_s=0.3, realtime=True, out=tmp_path / "off.mcap"))
    plain = _start_tuning(tmp_path / "off.mcap")
    assert plain["cpu"] is None and plain["sched_fifo"] is False


def _kernel_throttles_rt() -> bool:
    """The kernel's own word: real-time tasks get less than the whole of each sched_rt_period_us."""
    try:
        runtime = int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text())
        period = int(Path("/proc/sys/kernel/sched_rt_period_us").read_text())
    except (OSError, ValueError):
        return False
    return 0 <= runtime < period


@pytest.mark.realtime
@pytest.mark.skipif(len(CPUS) < 2, reason="the default pins only on a machine with two or more CPUs")
def test_a_loop_that_spins_its_whole_period_is_told_of_the_kernels_rt_throttling(tmp_path: Path) -> None:
    """At 1 kHz the default spin (1000 µs) is the whole period: where the kernel throttles real-time tasks
    and SCHED_FIFO was granted, the start event says the loop may be paused and names the knob; at
    400 Hz (spin 1 ms of 2.5 ms) it does not."""
    for rate, spins in ((1000, True), (400, False)):
        out = tmp_path / f"rt-{rate}.mcap"
        run_in_process(
            load_config(overrides=[f"loop.rate_hz={rate}"]), RunSpec(duration_s=0.2, realtime=True, out=out)
        )
        tuning = _start_tuning(out)
        said = [n for n in map(str, tuning["notes"]) if "sched_rt_runtime_us" in n]  # type: ignore[call-overload]
        expected = spins and tuning["sched_fifo"] is True and _kernel_throttles_rt()
        assert bool(said) is expected, (rate, tuning)
        if said:
            assert "pause it up to" in said[0] and "docs/loop.md" in said[0] and "\n" not in said[0]


@pytest.mark.skipif(len(CPUS) < 2, reason="the writer keeps off the loop's CPU only where there is another")
def test_the_log_writer_keeps_off_the_cpu_the_loop_takes(tmp_path: Path) -> None:
    """open_run_log starts the writer on every CPU but the one a clock-paced loop pins itself to."""
    from labd.loopproc.runlog import discard_run_log, open_run_log
    from labd.runs import resolve_run

    cfg = load_config()
    resolved = resolve_run(cfg, RunSpec(duration_s=0.5, realtime=True, out=tmp_path / "w.mcap"))
    ring, writer = open_run_log(resolved, backend_name="sim")
    try:
        status = Path(f"/proc/{writer.pid}/status").read_text().splitlines()
        allowed = next(ln.split(":", 1)[1].strip() for ln in status if ln.startswith("Cpus_allowed_list"))
        cpus = {int(c) for part in allowed.split(",") for c in _span(part)}
        assert CPUS[-1] not in cpus and cpus, allowed
    finally:
        discard_run_log(ring, writer, tmp_path / "w.mcap")


def _span(part: str) -> range:
    lo, _, hi = part.partition("-")
    return range(int(lo), int(hi or lo) + 1)
