"""The shared-memory hand-off ring: exact round trips, wrap-around, overflow, events, across processes."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from cart_schema import CART_SCHEMA, TICK_DTYPE, TICK_FIELDS

from labd.core.errors import LogError
from logs.ring import TickRing, capacity_for


def _row(k: int) -> list[float | int]:
    """A tick record whose every field is distinct and depends on k (ints beyond 2**53 included)."""
    out: list[float | int] = []
    for i, (_, kind) in enumerate(TICK_FIELDS):
        out.append((k << 20) + i + 2**60 if kind == "i8" else k * 1.000001 + i / 7.0)
    return out


def _expected(ks: range) -> np.ndarray:
    return np.array([tuple(_row(k)) for k in ks], dtype=TICK_DTYPE)


@pytest.fixture
def ring() -> TickRing:
    r = TickRing.create(64, CART_SCHEMA)
    yield r
    r.close()
    r.unlink()


def test_push_pop_round_trip_is_exact_across_wrap_around(ring: TickRing) -> None:
    got = []
    for k in range(200):  # three wraps of a 64-tick ring
        ring.push(_row(k))
        if k % 50 == 49:
            got.append(ring.pop(1000))
    got.append(ring.pop(1000))
    out = np.concatenate(got)
    assert out.dtype == TICK_DTYPE
    np.testing.assert_array_equal(out, _expected(range(200)))
    assert ring.produced == ring.consumed == 200
    assert ring.backlog == 0


def test_pop_is_a_copy_and_respects_max_n(ring: TickRing) -> None:
    for k in range(10):
        ring.push(_row(k))
    first = ring.pop(4)
    assert len(first) == 4 and ring.consumed == 4
    for k in range(10, 70):  # overwrites the slots `first` came from
        if ring.backlog < ring.capacity:
            ring.push(_row(k))
    np.testing.assert_array_equal(first, _expected(range(4)))


def test_overflow_raises_a_clear_log_error(ring: TickRing) -> None:
    for k in range(64):
        ring.push(_row(k))
    with pytest.raises(LogError, match="ring overflow"):
        ring.push(_row(64))
    ring.pop(1)
    ring.push(_row(64))  # one slot free again


def test_a_wrong_record_is_a_log_error(ring: TickRing) -> None:
    with pytest.raises(LogError, match="does not match the lab-cart schema"):
        ring.push([1.0, 2.0])
    with pytest.raises(LogError, match="does not match the lab-cart schema"):
        ring.push([0.5] * len(TICK_FIELDS))  # floats where t_ns, seq … are integers


def test_events_carry_kind_payload_and_tick_position(ring: TickRing) -> None:
    ring.push_event("run_start", {"rate_hz": 400.0})
    for k in range(3):
        ring.push(_row(k))
    ring.push_event("fault", {"code": 3, "reason": "travel limit"})
    events = ring.pop_events()
    assert [e.kind for e in events] == ["run_start", "fault"]
    assert events[0].tick == 0 and events[0].t_ns == 0
    assert events[1].tick == 3 and events[1].t_ns == _row(2)[0]
    assert events[1].payload == {"code": 3, "reason": "travel limit"}
    assert ring.pop_events() == []


def test_a_full_event_area_counts_drops_instead_of_failing(ring: TickRing) -> None:
    for i in range(300):
        ring.push_event("overrun", {"i": i})
    assert ring.events_dropped == 300 - 256
    got = ring.pop_events()
    assert [e.payload["i"] for e in got] == list(range(256))


def test_capacity_for_holds_seconds_of_ticks() -> None:
    assert capacity_for(5000.0, 4.0) == 20001
    assert capacity_for(10.0) == 4096
    with pytest.raises(LogError):
        TickRing.create(3, CART_SCHEMA)


def test_attach_to_a_missing_ring_is_a_log_error() -> None:
    with pytest.raises(LogError, match="does not exist"):
        TickRing.attach("labd-ring-0-deadbeef")


def test_a_producer_in_another_process_hands_over_every_tick_and_is_seen_to_exit() -> None:
    ring = TickRing.create(256, CART_SCHEMA)
    try:
        code = textwrap.dedent(
            f"""
            from logs.ring import TickRing
            r = TickRing.attach({ring.name!r})
            TICK_FIELDS = r.schema.fields  # the ring carries its schema
            for k in range(1000):
                while r.backlog >= r.capacity:
                    pass
                r.push([(k << 20) + i + 2**60 if t == "i8" else k * 1.000001 + i / 7.0
                        for i, (_, t) in enumerate(TICK_FIELDS)])
            r.push_event("run_stop", {{"ticks": 1000}})
            r.close()
            """
        )
        proc = subprocess.Popen([sys.executable, "-c", code])
        got = []
        deadline = time.monotonic() + 60
        try:
            while proc.poll() is None or ring.backlog:
                assert time.monotonic() < deadline, "the producer process did not finish"
                got.append(ring.pop(100))
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.wait() == 0
        out = np.concatenate(got)
        np.testing.assert_array_equal(out, _expected(range(1000)))
        assert ring.producer_pid == proc.pid
        assert not ring.producer_alive()
        assert [e.payload for e in ring.pop_events()] == [{"ticks": 1000}]
    finally:
        ring.close()
        ring.unlink()


def test_a_watched_process_is_alive_until_it_exits_zombie_or_reaped() -> None:
    """The loop asks every tenth of a second whether the writer lives (logs.ring._PidWatch): a running
    child is alive; once it has exited it is dead, before its parent reaps it (a zombie) and after."""
    from logs.ring import _PidWatch

    watch = _PidWatch()
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    try:
        assert watch.alive(child.pid) and watch.alive(child.pid)
        assert child.stdin is not None
        child.stdin.close()  # the child exits; nobody has reaped it yet
        deadline = time.monotonic() + 10
        while watch.alive(child.pid) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not watch.alive(child.pid)
        assert child.poll() == 0  # it was a zombie until now
        assert not watch.alive(child.pid) and not _PidWatch().alive(child.pid)
        assert not watch.alive(0)
    finally:
        child.kill()
        child.wait()
        watch.close()
