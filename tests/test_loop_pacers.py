"""The pacers against hand-built clocks: the DAQ's sample grid moving by whole periods, a host loop
falling behind, and the stop ramp's envelope, each computed here from the definitions in docs/loop.md."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from cart_schema import CART_SCHEMA

from labd.config import load_config
from labd.loop import LoopControl
from labd.loop.pacers import REANCHOR_SAMPLES, DaqPacer, FastPacer, HostPacer
from labd.loop.signals import LoopSignals
from labd.loop.stopramp import StopRamp
from labd.safety import SafetyMonitor
from logs.ring import TickRing

PERIOD_NS = 2_500_000  # 400 Hz
LATENCY_NS = 180_000  # the transport's fixed latency: sample time → host read


@pytest.fixture
def ring() -> Iterator[TickRing]:
    r = TickRing.create(64, CART_SCHEMA)
    try:
        yield r
    finally:
        r.close()
        r.unlink()


def test_a_daq_grid_that_moves_by_three_periods_is_late_until_it_re_anchors_and_counts_three_gap_ticks(
    ring: TickRing,
) -> None:
    pacer = DaqPacer(PERIOD_NS, ring)
    pacer.start()
    shift = 3 * PERIOD_NS + 40_000  # the DAQ lost three samples and its clock slipped by 40 µs
    got = []
    for k in range(20):
        sample_t = k * PERIOD_NS
        # before k = 8 the host reads LATENCY_NS after each sample; from k = 8 on, `shift` later
        t_read = 10**9 + sample_t + LATENCY_NS + (shift if k >= 8 else 0)
        got.append(pacer.lateness(t_read - 1000, t_read, sample_t, sample_t * 1e-9))
    assert got[:8] == [0] * 8
    # late by the shift until REANCHOR_SAMPLES one-period-spaced samples agree; from then on the floor
    # is the new grid. The first shifted sample comes 1 + 3 periods after its predecessor: not counted
    n_late = REANCHOR_SAMPLES
    assert got[8 : 8 + n_late] == [shift] * n_late
    assert got[8 + n_late :] == [0] * (20 - 8 - n_late)
    assert pacer.gap_ticks == 3
    events = ring.pop_events()
    assert [e.kind for e in events] == ["daq_gap"]
    assert events[0].payload["shift_us"] == pytest.approx(shift / 1000)


def test_daq_samples_that_arrive_late_but_not_one_period_apart_are_jitter_not_a_moved_grid(
    ring: TickRing,
) -> None:
    pacer = DaqPacer(PERIOD_NS, ring)
    late_ns = 2 * PERIOD_NS
    for k in range(12):
        sample_t = k * PERIOD_NS
        # every other sample is held back by two periods: the spacing is never one period
        t_read = sample_t + LATENCY_NS + (late_ns if k % 2 else 0)
        lateness = pacer.lateness(t_read, t_read, sample_t, 0.0)
        assert lateness == (late_ns if k % 2 else 0)
    assert pacer.gap_ticks == 0
    assert ring.pop_events() == []


def test_a_host_loop_behind_by_more_than_a_period_re_anchors_its_deadlines_instead_of_bursting(
    ring: TickRing,
) -> None:
    pacer = HostPacer(PERIOD_NS, 0, LoopSignals(LoopControl()))
    pacer.start()
    d0 = pacer.deadline
    assert pacer.lateness(d0 + 1000, d0 + 2000, 0, 0.0) == 1000
    assert pacer.deadline == d0 + PERIOD_NS  # on the grid: the next deadline one period on
    stall = 3 * PERIOD_NS + 7
    t_wake = d0 + PERIOD_NS + stall
    assert pacer.lateness(t_wake, t_wake, 0, 0.0) == stall
    assert pacer.deadline == t_wake + PERIOD_NS  # re-anchored at the late wake-up


def test_a_host_pacer_waits_until_its_deadline(ring: TickRing) -> None:
    pacer = HostPacer(PERIOD_NS, 1_000_000, LoopSignals(LoopControl()))
    pacer.start()
    assert pacer.wait() >= pacer.deadline


def test_a_fast_run_never_waits_and_is_never_late(ring: TickRing) -> None:
    pacer = FastPacer(ring)
    t0 = pacer.wait()
    assert pacer.wait() >= t0
    assert pacer.lateness(t0, t0 + 10**9, 0, 0.0) == 0
    pacer.keep_up(0.0)  # an empty ring: returns at once


def test_the_stop_ramp_is_a_linear_envelope_from_the_last_applied_command_to_zero() -> None:
    cfg = load_config()
    ticks = 8
    safety = SafetyMonitor(cfg.safety, period_s=0.0025, guards=[], n_axes=2, n_inputs=1)
    ramp = StopRamp(safety, ticks, 1)
    ramp.start([-4.0])
    out = []
    while not ramp.done:
        out.append(ramp.step([6.0], 0.0)[0])  # the law asks for more than the envelope allows
    # the envelope |4| · (ticks − 1 − i) / ticks, then 0 V on the ramp's last tick
    assert out == pytest.approx([4.0 * (ticks - 1 - i) / ticks for i in range(ticks)])
    assert len(out) == ticks and out[-1] == 0.0
