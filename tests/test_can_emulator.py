"""The emulated firmware's rules, tick by tick: the emulator in this process on python-can's
``virtual`` bus, with the real simulator behind it and frames sent by a second node on that bus."""

from __future__ import annotations

import itertools
import struct
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hw.base import BackendSetup, StatusFlags
from hw.can import protocol as proto
from hw.can.emulator import DaqEmulator
from labd.config import backend_setup, load_config

IDS = proto.FrameIds()
_channels = itertools.count()


class Node:
    """The host's end: sends frames, collects what the DAQ sends."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.seq = 0

    def send(self, frame_id: int, data: bytes | bytearray) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def command(self, volts: float, *, arm: bool = True, seq: int | None = None) -> None:
        if seq is None:
            self.seq = (self.seq + 1) & 0xFF
            seq = self.seq
        self.send(IDS.command, proto.pack_command(IDS.command, seq, arm, volts, 0))

    def frames(self) -> list[can.Message]:
        out = []
        while (msg := self.bus.recv(0.0)) is not None:
            out.append(msg)
        return out

    def samples(self) -> list[tuple[int, int, int, int]]:
        return [proto.unpack_sample(m.data) for m in self.frames() if m.arbitration_id == IDS.sample]


@pytest.fixture
def rig() -> Iterator[tuple[DaqEmulator, Node]]:
    channel = f"labd-firmware-{next(_channels)}"
    config = load_config(None, ["loop.rate_hz=400", "can.heartbeat_hz=0"])
    emulator = DaqEmulator(backend_setup(config), can.Bus(interface="virtual", channel=channel))
    node = Node(channel)
    try:
        yield emulator, node
    finally:
        emulator.close()
        node.bus.shutdown()


def _step(emulator: DaqEmulator, n: int = 1) -> None:
    for _ in range(n):
        emulator.poll()
        emulator.tick()


def test_the_watchdog_trips_after_exactly_n_ticks_without_a_command(rig: tuple[DaqEmulator, Node]) -> None:
    emulator, node = rig
    assert emulator.watchdog_ticks == 3
    node.command(2.0)
    _step(emulator)
    assert emulator.state is proto.DaqState.ARMED and emulator.output_volts == 2.0
    _step(emulator, 2)  # ticks 2 and 3 without a command: still inside the window
    assert emulator.state is proto.DaqState.ARMED
    node.frames()
    _step(emulator)  # the 4th tick without a command: more than 3 ticks
    assert emulator.state is proto.DaqState.FAULT and emulator.fault_code is proto.FaultCode.WATCHDOG
    frames = node.frames()
    faults = [m for m in frames if m.arbitration_id == IDS.fault]
    assert len(faults) == 1 and proto.unpack_fault(faults[0].data)[1] == proto.FaultCode.WATCHDOG
    _, status, _, _ = proto.unpack_sample([m for m in frames if m.arbitration_id == IDS.sample][-1].data)
    assert status & StatusFlags.WATCHDOG and status & StatusFlags.FAULT and not status & StatusFlags.ARMED
    # latched: an armed command is not enough, only an arm-bit edge 0 → 1 re-arms
    node.command(2.0)
    _step(emulator)
    assert emulator.state is proto.DaqState.FAULT and emulator.output_volts == 0.0
    node.command(0.0, arm=False)
    node.command(1.0)
    _step(emulator)
    assert emulator.state is proto.DaqState.ARMED and emulator.output_volts == 1.0
    assert emulator.stats.watchdog_trips == 1


def test_only_commands_inside_the_sequence_window_drive_the_output(rig: tuple[DaqEmulator, Node]) -> None:
    emulator, node = rig
    node.command(1.0, seq=10)
    _step(emulator)
    for delta, accepted in ((0, False), (4, False), (200, False), (255, False), (3, True), (1, True)):
        before = emulator.output_volts
        last = emulator._last_cmd_seq
        assert last is not None
        node.command(before + 0.5, seq=(last + delta) & 0xFF)
        emulator.poll()  # no ticks: the watchdog is not what this is about
        assert (emulator.output_volts != before) is accepted, delta
    assert emulator.stats.rejected_seq == 4


def test_a_bad_crc_never_reaches_the_output_and_is_reported(rig: tuple[DaqEmulator, Node]) -> None:
    emulator, node = rig
    node.command(0.5)
    _step(emulator)
    bad = proto.pack_command(IDS.command, node.seq + 1, True, 9.0, 0)
    bad[4] ^= 0x10
    node.send(IDS.command, bad)
    node.frames()
    _step(emulator)
    assert emulator.output_volts == 0.5 and emulator.stats.bad_crc == 1
    ((_, status, _, _),) = node.samples()
    assert status & StatusFlags.BAD_FRAME


# --- every frame, on a fresh emulator per example ----------------------------------------------------
_setups: dict[tuple[str, ...], BackendSetup] = {}


@contextmanager
def _fresh(*overrides: str) -> Iterator[tuple[DaqEmulator, Node]]:
    """A new emulator and host node on a bus of their own (the property tests' examples share nothing)."""
    key = ("loop.rate_hz=400", "can.heartbeat_hz=0", *overrides)
    if key not in _setups:
        _setups[key] = backend_setup(load_config(None, list(key)))
    channel = f"labd-firmware-{next(_channels)}"
    emulator = DaqEmulator(_setups[key], can.Bus(interface="virtual", channel=channel))
    node = Node(channel)
    try:
        yield emulator, node
    finally:
        emulator.close()
        node.bus.shutdown()


def _sealed(frame_id: int, body: bytes) -> bytes:
    """``body`` (the bytes after the CRC) behind its correct CRC byte: a frame only its content can refuse."""
    return bytes([proto.frame_crc(frame_id, b"\x00" + body)]) + body


def _config_frame(counter: int, period_us: int, watchdog: int, flags: int, hb: int) -> bytes:
    """A sealed HOST_CONFIG with any field values, those the packer refuses too (period 0, watchdog 0)."""
    return _sealed(IDS.config, struct.pack("<BIBB", counter, period_us | watchdog << 24, flags, hb))


_frames = st.one_of(
    st.tuples(st.sampled_from([IDS.command, IDS.config, IDS.ping, IDS.sample, 0x123]), st.binary(max_size=8)),
    # well-formed commands with any sequence number and arm bit: in the window or not
    st.builds(
        lambda seq, arm, mv: (IDS.command, bytes(proto.pack_command(IDS.command, seq, arm, mv / 1000, 0))),
        st.integers(0, 255),
        st.booleans(),
        st.integers(-32767, 32767),
    ),
    # sealed frames of the right length with any content: only their fields can refuse them
    st.tuples(st.just(IDS.config), st.binary(min_size=7, max_size=7)).map(lambda f: (f[0], _sealed(*f))),
    st.tuples(st.just(IDS.ping), st.binary(min_size=5, max_size=5)).map(lambda f: (f[0], _sealed(*f))),
    st.tuples(st.just(IDS.command), st.binary(min_size=5, max_size=5)).map(lambda f: (f[0], _sealed(*f))),
)


@settings(max_examples=200, deadline=None)
@given(
    watchdog=st.sampled_from([1, 2, 3, 7, 80, 255]),
    armed=st.booleans(),
    frames=st.lists(_frames, min_size=1, max_size=6),
)
def test_random_frames_move_the_output_only_when_they_are_valid_commands(
    watchdog: int, armed: bool, frames: list[tuple[int, bytes]]
) -> None:
    with _fresh(f"can.watchdog_ticks={watchdog}") as (emulator, node):
        if armed:
            node.command(0.25)
            _step(emulator)
        for frame_id, data in frames:
            before, last, window = emulator.output_volts, emulator._last_cmd_seq, emulator.watchdog_ticks
            state = emulator.state
            node.send(frame_id, data)
            emulator.poll()  # must not raise, whatever the frame
            is_command = frame_id == IDS.command and len(data) == proto.COMMAND_DLC
            valid = is_command and proto.crc_ok(frame_id, data) and data[2] & ~0x01 == 0  # arm: bit 0
            in_window = valid and (last is None or 1 <= proto.seq_delta(data[1], last) <= window)
            if valid and in_window and state is not proto.DaqState.FAULT:
                _, arm, volts, _ = proto.unpack_command(data)
                assert emulator.output_volts == (volts if arm else 0.0)
            elif not (valid and in_window):
                assert emulator.output_volts == before, (frame_id, data.hex(), last, window)
            if frame_id == IDS.config and state is proto.DaqState.ARMED:
                assert emulator.state is proto.DaqState.ARMED and emulator.watchdog_ticks == window
            emulator.tick()  # must not raise either
            assert emulator.plant.armed  # the plant behind the DAQ still runs


# the limits a DAQ_CONFIG_ACK refuses by (docs/can.md): the DAQ's 20 kHz tick, the simulator's 10 s
# step, a watchdog of at least one tick, on-blocks the only flag bit, never while armed
MIN_PERIOD_US, MAX_PERIOD_US = 50, 10_000_000


def _expected_result(state: str, period_us: int, watchdog: int, flags: int) -> proto.ConfigResult:
    if state == "armed":
        return proto.ConfigResult.REFUSED_WHILE_ARMED
    if watchdog < 1 or not MIN_PERIOD_US <= period_us <= MAX_PERIOD_US:
        return proto.ConfigResult.RATE_OUT_OF_RANGE
    if flags & ~0x01:
        return proto.ConfigResult.NOT_SUPPORTED
    return proto.ConfigResult.OK


def _bring_to(emulator: DaqEmulator, node: Node, state: str) -> None:
    """The cart moved off its start by 5 V, then the DAQ left idle, armed or latched."""
    for _ in range(10):
        node.command(5.0)
        _step(emulator)
    if state == "idle":
        node.command(0.0, arm=False)
        _step(emulator)
    elif state == "fault":
        _step(emulator, emulator.watchdog_ticks + 1)
    assert emulator.state.name.lower() == state
    node.frames()


@settings(max_examples=150, deadline=None)
@given(
    state=st.sampled_from(["idle", "armed", "fault"]),
    counter=st.integers(0, 255),
    period_us=st.integers(0, proto.PERIOD_US_MAX),
    watchdog=st.integers(0, 255),
    flags=st.integers(0, 255),
    hb=st.integers(0, 255),
)
@example(state="idle", counter=1, period_us=14_350_000, watchdog=3, flags=0, hb=10)  # the emulator killer
@example(state="idle", counter=2, period_us=MAX_PERIOD_US, watchdog=255, flags=1, hb=255)
@example(state="idle", counter=3, period_us=MAX_PERIOD_US + 1, watchdog=1, flags=0, hb=0)
@example(state="fault", counter=4, period_us=MIN_PERIOD_US, watchdog=1, flags=1, hb=255)
@example(state="fault", counter=5, period_us=MIN_PERIOD_US - 1, watchdog=3, flags=0, hb=0)
@example(state="idle", counter=6, period_us=2500, watchdog=0, flags=0, hb=0)
@example(state="idle", counter=7, period_us=2500, watchdog=3, flags=0x80, hb=0)
@example(state="armed", counter=8, period_us=2500, watchdog=255, flags=0, hb=10)  # the mid-run widening
def test_every_sealed_config_frame_is_applied_whole_or_refused_with_nothing_changed(
    state: str, counter: int, period_us: int, watchdog: int, flags: int, hb: int
) -> None:
    with _fresh() as (emulator, node):
        _bring_to(emulator, node, state)
        before = (emulator.state, emulator.fault_code, emulator.output_volts, emulator.period_s,
                  emulator.watchdog_ticks, emulator.on_blocks, emulator.heartbeat_hz)  # fmt: skip
        node.send(IDS.config, _config_frame(counter, period_us, watchdog, flags, hb))
        reconfigured = emulator.poll()
        expected = _expected_result(state, period_us, watchdog, flags)
        (ack,) = [m for m in node.frames() if m.arbitration_id == IDS.config_ack]
        assert proto.crc_ok(IDS.config_ack, ack.data)
        ack_counter, ack_period_us, ack_watchdog, result, _ = proto.unpack_config_ack(ack.data)
        assert (ack_counter, result) == (counter, expected)
        assert reconfigured is (expected is proto.ConfigResult.OK)
        if expected is proto.ConfigResult.OK:
            assert (ack_period_us, ack_watchdog) == (period_us, watchdog)
            assert emulator.state is proto.DaqState.IDLE and emulator.output_volts == 0.0
            assert emulator.period_s == pytest.approx(period_us * 1e-6)
            assert emulator.watchdog_ticks == watchdog
            assert emulator.plant.period_s == pytest.approx(period_us * 1e-6)
            assert emulator.plant.on_blocks is bool(flags & 1)
        else:
            # the ack carries what stays in force, and all of it stayed
            assert (ack_period_us, ack_watchdog) == (2500, 3)
            assert before == (emulator.state, emulator.fault_code, emulator.output_volts, emulator.period_s,
                              emulator.watchdog_ticks, emulator.on_blocks, emulator.heartbeat_hz)  # fmt: skip
            assert emulator.plant.period_s == pytest.approx(2.5e-3) and not emulator.plant.on_blocks
        emulator.tick()  # the next tick runs on whatever is in force
        ((_, status, cart, _),) = node.samples()
        # a restarted plant is back at sim.initial (the cart at 0 counts); a refusal left the cart where
        # 5 V had moved it
        assert (cart == 0) is (expected is proto.ConfigResult.OK), cart
        assert bool(status & StatusFlags.ARMED) is (emulator.state is proto.DaqState.ARMED)


def test_an_on_blocks_config_the_plant_cannot_do_is_refused_and_changes_nothing() -> None:
    # sim.plant.a2_kg = 0: no drive inertia, so the lifted cart has nothing to move (5.27)
    with _fresh("sim.plant.a2_kg=0") as (emulator, node):
        node.send(IDS.config, _config_frame(1, 2000, 5, 0x01, 0))
        assert emulator.poll() is False
        (ack,) = [m for m in node.frames() if m.arbitration_id == IDS.config_ack]
        assert proto.unpack_config_ack(ack.data)[:4] == (1, 2500, 3, proto.ConfigResult.NOT_SUPPORTED)
        assert (emulator.period_s, emulator.watchdog_ticks, emulator.on_blocks) == (2.5e-3, 3, False)
        emulator.tick()
        # the same frame without on-blocks is honoured
        node.send(IDS.config, _config_frame(2, 2000, 5, 0x00, 0))
        assert emulator.poll() is True
        (ack,) = [m for m in node.frames() if m.arbitration_id == IDS.config_ack]
        assert proto.unpack_config_ack(ack.data)[:4] == (2, 2000, 5, proto.ConfigResult.OK)
        emulator.tick()
        assert emulator.stats.configs == 1 and emulator.stats.configs_refused == 1


def test_configuration_disarms_clears_a_latch_and_sets_rate_watchdog_and_on_blocks(
    rig: tuple[DaqEmulator, Node],
) -> None:
    emulator, node = rig
    node.command(2.0)
    _step(emulator, 6)  # watchdog trip
    assert emulator.state is proto.DaqState.FAULT
    node.frames()
    node.send(IDS.config, proto.pack_config(IDS.config, 7, 1000, 5, True, 0))
    assert emulator.poll() is True
    assert emulator.state is proto.DaqState.IDLE and emulator.output_volts == 0.0
    assert emulator.period_s == pytest.approx(1e-3) and emulator.watchdog_ticks == 5
    (ack,) = [m for m in node.frames() if m.arbitration_id == IDS.config_ack]
    assert proto.unpack_config_ack(ack.data)[:4] == (7, 1000, 5, proto.ConfigResult.OK)
    emulator.tick()
    ((_, status, _, _),) = node.samples()
    assert status & StatusFlags.ON_BLOCKS and not status & StatusFlags.FAULT
    # while armed, a configuration frame is refused and changes nothing: the host disarms first
    node.command(1.0)
    _step(emulator)
    node.frames()
    node.send(IDS.config, proto.pack_config(IDS.config, 8, 2500, 3, False, 0))
    assert emulator.poll() is False
    assert emulator.state is proto.DaqState.ARMED and emulator.output_volts == 1.0
    assert emulator.period_s == pytest.approx(1e-3) and emulator.watchdog_ticks == 5
    (ack,) = [m for m in node.frames() if m.arbitration_id == IDS.config_ack]
    assert proto.unpack_config_ack(ack.data)[:4] == (8, 1000, 5, proto.ConfigResult.REFUSED_WHILE_ARMED)
    node.command(0.0, arm=False)
    node.send(IDS.config, proto.pack_config(IDS.config, 8, 2500, 3, False, 0))
    assert emulator.poll() is True
    assert emulator.state is proto.DaqState.IDLE and emulator.output_volts == 0.0
    # an out-of-range rate is refused and changes nothing
    node.frames()
    node.send(IDS.config, proto.pack_config(IDS.config, 9, 10, 3, False, 0))  # 100 kHz
    assert emulator.poll() is False and emulator.period_s == pytest.approx(2.5e-3)
    (ack,) = [m for m in node.frames() if m.arbitration_id == IDS.config_ack]
    assert proto.unpack_config_ack(ack.data)[3] == proto.ConfigResult.RATE_OUT_OF_RANGE


def test_ping_is_answered_with_its_token(rig: tuple[DaqEmulator, Node]) -> None:
    emulator, node = rig
    node.send(IDS.ping, proto.pack_ping(IDS.ping, 3, 123456789))
    emulator.poll()
    (pong,) = [m for m in node.frames() if m.arbitration_id == IDS.pong]
    assert proto.crc_ok(IDS.pong, pong.data) and proto.unpack_ping(pong.data) == (3, 123456789)


def test_the_emulated_cart_moves_under_a_command_as_the_simulator_does(rig: tuple[DaqEmulator, Node]) -> None:
    from hw.sim_base import SimBackend, open_sim

    emulator, node = rig
    plant = emulator.plant
    assert isinstance(plant, SimBackend)
    reference = open_sim(plant.rig, plant.sim, period_s=emulator.period_s)
    reference.configure(period_s=emulator.period_s)
    reference.arm()
    expected = [reference.read()]
    node.frames()
    emulator.tick()  # t = 0
    for _ in range(100):
        node.command(3.0)
        _step(emulator)
        reference.write(3.0)
        expected.append(reference.read())
    reference.close()
    got = node.samples()
    assert [(c, p & 0xFFFF) for _, _, c, p in got] == [(s.counts[0], s.counts[1] & 0xFFFF) for s in expected]
    assert got[-1][2] > 0
