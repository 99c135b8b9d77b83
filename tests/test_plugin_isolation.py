"""A plugin in its own process, in real-time runs at 400 Hz on the simulator: one that stalls 20 ms in
one call, one that kills its own process, a destabilising one, one that raises, one that answers NaN
and one that answers twice the input limit. The loop never waits past the deadline: the fallback acts
on the tick where the problem appears, no safety fault latches, the pendulum stays within half of its
limit, and the log says why (per tick and as events)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from plugin_support import MISBEHAVING_LAWS, example_plugins_installed

from controllers import registry
from controllers.simplex import Mode, Reason
from labd.config import load_config
from labd.loopproc import run_in_process
from labd.runs import RunSpec
from logs.reader import open_log

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


@pytest.fixture(scope="module")
def laws(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    tmp = tmp_path_factory.mktemp("iso")
    with example_plugins_installed(tmp):
        path = tmp / "laws.py"
        path.write_text(MISBEHAVING_LAWS)
        yield path


def _run(kind: str, tmp: Path, *extra: str) -> tuple[dict, np.ndarray, list]:
    cfg = load_config(overrides=[f"log.dir='{tmp}'", "sim.clock='host'", *extra])
    spec = RunSpec(kind="trajectory", controller=kind, duration_s=3.0, realtime=True)
    result = run_in_process(cfg, spec, "sim")
    log = open_log(result.log_path)
    return result.summary, log.ticks(), log.events()


@pytest.mark.parametrize(("law", "reason"), [("StallsOnce", Reason.LATE), ("KillsItself", Reason.DEAD)])
def test_an_isolated_plugin_that_stalls_or_dies_is_a_fallback_tick_not_a_late_one(
    laws: Path, tmp_path: Path, law: str, reason: Reason
) -> None:
    kind = registry.load_file(f"{laws}:{law}")
    summary, ticks, events = _run(kind, tmp_path)
    assert summary["status"] == "done" and summary["faults"] == [], summary["faults"]
    assert summary["pacing"] == "host"
    # the loop never waited for the plugin: no tick's control step anywhere near the 20 ms stall (it
    # waits at most the deadline, 1 ms at 400 Hz)
    assert ticks["control_ns"].max() < 15_000_000
    t = ticks["t_ns"] * 1e-9
    mode, why = ticks["supervisor_mode"], ticks["supervisor_reason"]
    k_bad = int(np.argmax(t >= 1.0 - 1e-9))
    # the fallback acts on that tick: no answer in time (a dying process may still exist at the
    # deadline; it is found gone once its exit completes, within 0.1 s)
    assert mode[k_bad] == Mode.FALLBACK and why[k_bad] in (Reason.LATE, reason)
    assert np.isnan(ticks["candidate_volts"][k_bad])
    if reason is Reason.DEAD:
        k_dead = int(np.argmax(why == Reason.DEAD))
        assert k_bad <= k_dead <= k_bad + 40
        assert (mode[k_bad:] == Mode.FALLBACK).all()  # for the rest of the run
        assert (why[k_dead:] == Reason.DEAD).all()
    else:
        assert (why[k_bad + 40 :] != Reason.LATE).any()  # it answers again after its stall
    assert np.abs(ticks["theta_rad"]).max() <= 0.5 * 0.6  # half of safety.pendulum_limit_rad
    switches = [e for e in events if e.kind == "supervisor"]
    assert switches and summary["supervisor_switches"] == len(switches)
    if reason is Reason.DEAD:
        assert summary["supervisor_first_t_s"] <= t[k_bad]
    start = next(e for e in events if e.kind == "run_start")
    assert start.payload["supervisor"]["c"] == pytest.approx(summary["supervisor_c"])


@pytest.mark.parametrize(
    ("law", "t_bad", "reason"),
    [
        ("Flipped", None, Reason.CERTIFICATE),
        ("RaisesAfter2s", 2.0, Reason.RAISED),
        ("NanAfter1s", 1.0, Reason.NON_FINITE),
        ("TwiceTheLimit", 1.0, Reason.OUT_OF_RANGE),
    ],
)
def test_a_misbehaving_isolated_plugin_in_real_time_ends_done_with_the_rig_safe(
    laws: Path, tmp_path: Path, law: str, t_bad: float | None, reason: Reason
) -> None:
    kind = registry.load_file(f"{laws}:{law}")
    summary, ticks, _ = _run(kind, tmp_path)
    assert summary["status"] == "done" and summary["faults"] == [], summary["faults"]  # no fault latches
    assert np.abs(ticks["theta_rad"]).max() <= 0.5 * 0.6  # half of safety.pendulum_limit_rad
    assert np.abs(ticks["x_m"]).max() <= 0.5 * 0.45  # half of safety.travel_limit_m
    assert ticks["control_ns"].max() < 15_000_000
    mode, why = ticks["supervisor_mode"], ticks["supervisor_reason"]
    assert (why == reason).any()
    if t_bad is not None:
        t = ticks["t_ns"] * 1e-9
        k_bad = int(np.argmax(t >= t_bad - 1e-9))
        # the fallback acts on the tick where the problem appears (late if, on a loaded machine, the
        # answer missed its deadline on that very tick), and drives from then on
        assert mode[k_bad] == Mode.FALLBACK and why[k_bad] in (reason, Reason.LATE)
        assert (mode[k_bad:] == Mode.FALLBACK).all()


def test_a_plugin_that_never_yields_loses_its_real_time_priority_until_it_answers_again(
    laws: Path, tmp_path: Path
) -> None:
    """A plugin that spins 0.5 s without yielding, at 1 s: the fallback drives, and from 10 ms without
    an answer (isolation.DEMOTE_AFTER_S) its process runs at ordinary priority, so the other CPU is
    shared again with the log writer and the daemon (every tick is logged); once it answers again it
    gets its real-time priority back, and the log says both (``plugin`` events)."""
    kind = registry.load_file(f"{laws}:SpinsHalfASecond")
    summary, ticks, events = _run(kind, tmp_path)
    assert summary["status"] == "done" and summary["faults"] == [], summary["faults"]
    assert len(ticks) == summary["ticks"] == 1200  # 3 s at 400 Hz, every tick in the log
    t = ticks["t_ns"] * 1e-9
    why = ticks["supervisor_reason"]
    stuck = (t >= 1.0 + 2.5e-3) & (t < 1.45)
    assert (why[stuck] == Reason.LATE).all()
    assert (why[t > 1.6] != Reason.LATE).any()  # it answers again
    assert np.abs(ticks["theta_rad"]).max() <= 0.5 * 0.6
    start = next(e for e in events if e.kind == "run_start")
    said = [e.payload for e in events if e.kind == "plugin"]
    if not start.payload["tuning"]["sched_fifo"]:
        assert said == []  # an ordinary process already: nothing to give up
        return
    assert [p["priority"] for p in said] == ["ordinary", "real-time"], said
    # 10 ms after the first late request (the first tick at or after 1 s), judged at a request: within
    # a few periods (2.5 ms)
    assert 1.0 + 0.010 <= said[0]["t_s"] <= 1.0 + 0.010 + 4 * 2.5e-3, said
    assert 1.5 - 2.5e-3 <= said[1]["t_s"] <= 1.6, said


def test_a_plugin_that_leaks_memory_is_stopped_at_its_limit_and_the_run_goes_on_on_the_fallback(
    laws: Path, tmp_path: Path
) -> None:
    """50 MB/s against a 64 MB limit: its process ends after about 64 / 50 = 1.3 s of the run (what the
    example answered at arming aside), the fallback drives from then on, and the run ends done."""
    kind = registry.load_file(f"{laws}:Leaks")
    summary, ticks, events = _run(kind, tmp_path, "supervisor.memory_limit_mb=64")
    assert summary["status"] == "done" and summary["faults"] == [], summary["faults"]
    t = ticks["t_ns"] * 1e-9
    why, mode = ticks["supervisor_reason"], ticks["supervisor_mode"]
    assert (why == Reason.DEAD).any(), "the leaking process was never stopped"
    k_dead = int(np.argmax(why == Reason.DEAD))
    assert 0.6 < t[k_dead] < 2.0, t[k_dead]
    assert (mode[k_dead:] == Mode.FALLBACK).all() and (why[k_dead:] == Reason.DEAD).all()
    assert np.abs(ticks["theta_rad"]).max() <= 0.5 * 0.6
    assert ticks["control_ns"].max() < 15_000_000
    switch = [e for e in events if e.kind == "supervisor" and e.payload["reason"] == "dead"]
    assert len(switch) == 1 or summary["supervisor_first_reason"] == "late"
