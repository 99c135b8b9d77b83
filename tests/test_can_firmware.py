"""The emulated firmware's rules, tick by tick: the emulator in this process on python-can's
``virtual`` bus, with the real simulator behind it and frames sent by a second node on that bus."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hw.base import StatusFlags
from hw.can import protocol as proto
from hw.can.firmware import DaqEmulator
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
    (_, status, _, _), = node.samples()
    assert status & StatusFlags.BAD_FRAME


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    frame_id=st.sampled_from([IDS.command, IDS.command, IDS.config, IDS.ping, IDS.sample, 0x123]),
    data=st.one_of(
        st.binary(min_size=0, max_size=8),
        # well-formed commands with any sequence number: in the window or not
        st.builds(
            lambda seq, mv: bytes(proto.pack_command(IDS.command, seq, True, mv / 1000, 0)),
            st.integers(0, 255),
            st.integers(-10000, 10000),
        ),
    ),
)
def test_random_frames_move_the_output_only_when_they_are_valid_commands(
    rig: tuple[DaqEmulator, Node], frame_id: int, data: bytes
) -> None:
    emulator, node = rig
    if emulator.state is not proto.DaqState.ARMED:
        node.command(0.25)
        _step(emulator)
    before, last = emulator.output_volts, emulator._last_cmd_seq
    node.send(frame_id, data)
    emulator.poll()
    valid = frame_id == IDS.command and len(data) == proto.COMMAND_DLC and proto.crc_ok(frame_id, data)
    in_window = last is not None and len(data) > 1 and 1 <= proto.seq_delta(data[1], last) <= 3
    if emulator.output_volts != before:
        assert valid and in_window
    elif valid and in_window and data[2] & 1:
        assert proto.unpack_command(data)[2] == pytest.approx(before)  # accepted, same value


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
    (_, status, _, _), = node.samples()
    assert status & StatusFlags.ON_BLOCKS and not status & StatusFlags.FAULT
    # while armed, a configuration frame zeroes the output first
    node.command(1.0)
    _step(emulator)
    node.send(IDS.config, proto.pack_config(IDS.config, 8, 2500, 3, False, 0))
    emulator.poll()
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
    from hw.sim import SimBackend

    emulator, node = rig
    plant = emulator.plant
    assert isinstance(plant, SimBackend)
    reference = SimBackend(plant.rig, plant.sim, period_s=emulator.period_s)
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
    assert [(c, p & 0xFFFF) for _, _, c, p in got] == [
        (s.counts[0], s.counts[1] & 0xFFFF) for s in expected
    ]
    assert got[-1][2] > 0
