"""The emulator's adapter end of slcan against python-can's own ``slcan`` interface on a pty pair."""

from __future__ import annotations

import time

import can
import pytest

from hw.can.slcan_device import SlcanDeviceBus, open_pty, parse_frame_line


def _recv(bus: can.BusABC, timeout_s: float = 2.0) -> can.Message:
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        msg = bus.recv(remaining)
        if msg is not None:
            return msg
    raise AssertionError("no frame")


def test_frames_cross_a_pty_between_python_cans_slcan_and_the_adapter_end() -> None:
    master, slave, path = open_pty()
    device = SlcanDeviceBus(master, channel=path, keep_open=(slave,))
    host = can.Bus(interface="slcan", channel=path, bitrate=1_000_000, sleep_after_open=0)
    try:
        host.send(can.Message(arbitration_id=0x110, data=bytes([1, 2, 3, 4, 5, 6]), is_extended_id=False))
        got = _recv(device)
        assert device.host_open  # python-can opened the channel with "O"
        assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x110, bytes(range(1, 7)), False)
        for msg in (
            can.Message(arbitration_id=0x100, data=bytes(range(8)), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=b"\x07", is_extended_id=True),
            can.Message(arbitration_id=0x100, data=bytes(range(12)), is_extended_id=False, is_fd=True,
                        bitrate_switch=True),
        ):  # fmt: skip
            device.send(msg)
            back = _recv(host)
            assert back.arbitration_id == msg.arbitration_id and bytes(back.data) == bytes(msg.data)
            assert back.is_extended_id == msg.is_extended_id and back.is_fd == msg.is_fd
        assert device.bad_lines == 0
    finally:
        host.shutdown()
        device.shutdown()


def test_malformed_lines_are_refused() -> None:
    assert parse_frame_line(b"O") is None  # a command, not a frame
    with pytest.raises(ValueError):
        parse_frame_line(b"t1003AABB")  # DLC 3 with two data bytes
    with pytest.raises(ValueError):
        parse_frame_line(b"t10G1AA")
