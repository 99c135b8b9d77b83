"""The DAQ wire protocol: struct packers against cantools reading the shipped DBC, CRC-8/AUTOSAR
against crccheck's independent implementation, sequence and counter arithmetic."""

from __future__ import annotations

import math

import pytest
from crccheck.crc import Crc8Autosar
from hypothesis import given
from hypothesis import strategies as st

from hw.can import protocol as proto
from labd.config import load_config

IDS = proto.FrameIds()
DB = proto.load_dbc()

u8 = st.integers(0, 255)


def _crc_reference(frame_id: int, data: bytes) -> int:
    return Crc8Autosar.calc(bytes([(frame_id >> 8) & 0xFF, frame_id & 0xFF]) + data[1:])


def test_crc8_autosar_check_value_and_independent_implementation() -> None:
    # the catalogue check value of CRC-8/AUTOSAR (poly 0x2F, init 0xFF, xorout 0xFF)
    assert proto.crc8_autosar(b"123456789") == 0xDF
    assert Crc8Autosar.calc(b"123456789") == 0xDF
    for payload in (b"", b"\x00", b"\xff" * 7, bytes(range(64))):
        assert proto.crc8_autosar(payload) == Crc8Autosar.calc(payload)


@given(st.integers(0, 0x7FF), st.binary(min_size=1, max_size=8))
def test_frame_crc_covers_the_id_and_the_data(frame_id: int, data: bytes) -> None:
    assert proto.frame_crc(frame_id, data) == _crc_reference(frame_id, data)


def test_the_crc_catches_every_single_bit_error_and_a_wrong_id() -> None:
    frame = proto.pack_sample(IDS.sample, 17, 0x01, 12345, -678)
    assert proto.crc_ok(IDS.sample, frame)
    for byte in range(len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[byte] ^= 1 << bit
            assert not proto.crc_ok(IDS.sample, bad), (byte, bit)
    assert not proto.crc_ok(IDS.command, frame)  # the same bytes on another id fail


def test_the_dbc_ids_and_lengths_are_the_protocols() -> None:
    for name, frame_id in IDS.by_message().items():
        assert DB.get_message_by_name(name).frame_id == frame_id
    lengths = {
        "DAQ_SAMPLE": proto.SAMPLE_DLC,
        "HOST_COMMAND": proto.COMMAND_DLC,
        "DAQ_FAULT": proto.FAULT_DLC,
        "DAQ_STATUS": proto.STATUS_DLC,
        "HOST_CONFIG": proto.CONFIG_DLC,
        "DAQ_CONFIG_ACK": proto.CONFIG_DLC,
        "HOST_PING": proto.PING_DLC,
        "DAQ_PONG": proto.PING_DLC,
    }
    for name, dlc in lengths.items():
        assert DB.get_message_by_name(name).length == dlc, name
    # the config's default ids are the DBC's
    cfg_ids = load_config().can.ids.model_dump()
    assert proto.FrameIds(**cfg_ids) == IDS


@given(u8, u8, st.integers(proto.CART_COUNTS_MIN, proto.CART_COUNTS_MAX), st.integers(-(1 << 20), 1 << 20))
def test_sample_frame_matches_the_dbc(seq: int, status: int, cart: int, pendulum: int) -> None:
    data = proto.pack_sample(IDS.sample, seq, status, cart, pendulum)
    decoded = DB.decode_message(IDS.sample, bytes(data), decode_choices=False)
    assert decoded["Seq"] == seq
    assert decoded["CartCounts"] == cart
    assert decoded["PendulumCounts16"] == ((pendulum + 0x8000) & 0xFFFF) - 0x8000
    bits = ["Armed", "Fault", "Watchdog", "Saturated", "OnBlocks", "Stuck", "Stale", "BadFrame"]
    assert sum(int(decoded[f"Status{b}"]) << i for i, b in enumerate(bits)) == status
    assert decoded["Crc"] == _crc_reference(IDS.sample, bytes(data))
    # and back: what cantools encodes, struct unpacks
    again = DB.encode_message(IDS.sample, decoded)
    assert proto.unpack_sample(again) == (seq, status, cart, decoded["PendulumCounts16"])


@given(u8, st.booleans(), st.integers(-32767, 32767), u8)
def test_command_frame_matches_the_dbc(seq: int, arm: bool, millivolts: int, sample_seq: int) -> None:
    volts = millivolts / 1000.0
    data = proto.pack_command(IDS.command, seq, arm, volts, sample_seq)
    decoded = DB.decode_message(IDS.command, bytes(data))
    assert decoded["Seq"] == seq and decoded["Arm"] == int(arm) and decoded["SampleSeq"] == sample_seq
    assert decoded["Volts"] == pytest.approx(volts, abs=1e-9)
    assert decoded["Crc"] == _crc_reference(IDS.command, bytes(data))
    seq2, arm2, volts2, sample2 = proto.unpack_command(DB.encode_message(IDS.command, decoded))
    assert (seq2, arm2, sample2) == (seq, arm, sample_seq)
    assert volts2 == pytest.approx(volts, abs=1e-9)


def test_command_volts_round_to_a_millivolt_and_refuse_what_the_field_cannot_carry() -> None:
    assert proto.volts_to_millivolts(1.23449) == 1234
    assert proto.volts_to_millivolts(-10.0) == -10000
    for bad in (40.0, -32.8, math.nan, math.inf):
        with pytest.raises(ValueError, match="cannot be sent"):
            proto.volts_to_millivolts(bad)


@given(u8, st.integers(1, 1 << 20), st.integers(1, 255), st.booleans(), u8)
def test_config_and_ack_frames_match_the_dbc(
    counter: int, period_us: int, watchdog: int, on_blocks: bool, hb: int
) -> None:
    data = proto.pack_config(IDS.config, counter, period_us, watchdog, on_blocks, hb)
    d = DB.decode_message(IDS.config, bytes(data))
    assert (d["Counter"], d["PeriodUs"], d["WatchdogTicks"], d["OnBlocks"], d["HeartbeatHz"]) == (
        counter,
        period_us,
        watchdog,
        int(on_blocks),
        hb,
    )
    assert proto.unpack_config(data) == (counter, period_us, watchdog, on_blocks, hb)
    ack = proto.pack_config_ack(IDS.config_ack, counter, period_us, watchdog, 0)
    a = DB.decode_message(IDS.config_ack, bytes(ack), decode_choices=False)
    assert (a["Counter"], a["PeriodUs"], a["WatchdogTicks"], a["Result"], a["FirmwareVersion"]) == (
        counter,
        period_us,
        watchdog,
        0,
        proto.FIRMWARE_VERSION,
    )
    assert proto.crc_ok(IDS.config_ack, ack)


def test_status_fault_and_ping_frames_match_the_dbc() -> None:
    s = proto.DaqStatus(
        counter=7, state=2, fault_code=1, bad_crc_count=300, rejected_count=5, late_command_count=70000
    )
    data = proto.pack_status(IDS.status, s)
    d = DB.decode_message(IDS.status, bytes(data))
    assert d["State"] == "fault" and d["FaultCode"] == "watchdog"
    assert d["BadCrcCount"] == 300 % 256 and d["LateCommandCount"] == 70000 % 65536
    assert proto.unpack_status(data) == proto.DaqStatus(7, 2, 1, 300 % 256, 5, 70000 % 65536)
    fault = proto.pack_fault(IDS.fault, 3, proto.FaultCode.WATCHDOG)
    assert DB.decode_message(IDS.fault, bytes(fault))["FaultCode"] == "watchdog"
    ping = proto.pack_ping(IDS.ping, 9, 0xDEADBEEF)
    assert DB.decode_message(IDS.ping, bytes(ping))["Token"] == 0xDEADBEEF
    assert proto.unpack_ping(ping) == (9, 0xDEADBEEF)


def test_moved_frame_ids_move_the_dbc_too() -> None:
    moved = proto.FrameIds(sample=0x101, command=0x111)
    db = proto.load_dbc(moved)
    assert db.get_message_by_name("DAQ_SAMPLE").frame_id == 0x101
    data = proto.pack_sample(moved.sample, 1, 0, 5, 6)
    assert db.decode_message(0x101, bytes(data))["CartCounts"] == 5


def test_sequence_and_pendulum_counter_arithmetic() -> None:
    assert proto.seq_delta(0, 255) == 1
    assert proto.seq_delta(5, 5) == 0
    assert proto.seq_delta(4, 5) == 255
    # a pendulum spinning through many revolutions: 16-bit samples unwrap to the true count
    true_counts = [int(1000 * k) for k in range(-300, 300)]  # ±300000 counts, far beyond int16
    extended = true_counts[0]
    for c in true_counts[1:]:
        extended = proto.unwrap16(extended, ((c + 0x8000) & 0xFFFF) - 0x8000)
        assert extended == c


def test_packers_refuse_fields_that_do_not_fit() -> None:
    with pytest.raises(ValueError, match="24-bit"):
        proto.pack_sample(IDS.sample, 0, 0, 1 << 23, 0)
    with pytest.raises(ValueError, match="period"):
        proto.pack_config(IDS.config, 0, 0, 3, False, 10)
    with pytest.raises(ValueError, match="watchdog"):
        proto.pack_config(IDS.config, 0, 2500, 0, False, 10)


def test_can_config_errors_name_the_key_and_the_unit() -> None:
    from labd.core.errors import ConfigError

    with pytest.raises(ConfigError, match=r"can.watchdog_ticks: 0 is not >= 1 \(ticks without a valid"):
        load_config(None, ["can.watchdog_ticks=0"])
    with pytest.raises(ConfigError, match=r"can.ids.sample: 2048 is not <= 2047 \(11-bit CAN id"):
        load_config(None, ["can.ids.sample=2048"])
    with pytest.raises(ConfigError, match="frame ids must be distinct"):
        load_config(None, ["can.ids.command=256"])
    with pytest.raises(ConfigError, match=r"can.bogus: unknown key"):
        load_config(None, ["can.bogus=1"])
