"""Bus physics: frame lengths against a bit-level classic CAN frame builder (real CRC-15, real
stuffing), the 111–135 bits of docs/can.md, and the docs' table being the function's output."""

from __future__ import annotations

from pathlib import Path

from hypothesis import given
from hypothesis import strategies as st

from hw.can import busload
from hw.can.busload import BusTiming, bus_load, frame_bits, max_rate_hz


def _bits(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _stuff(bits: list[int]) -> list[int]:
    out: list[int] = []
    run_bit, run = None, 0
    for b in bits:
        out.append(b)
        if b == run_bit:
            run += 1
        else:
            run_bit, run = b, 1
        if run == 5:
            out.append(1 - b)
            run_bit, run = 1 - b, 1
    return out


def _classic_frame_length(frame_id: int, data: bytes) -> int:
    """Bits on the wire of a real base-format frame, built bit by bit (ISO 11898-1)."""
    head = [0, *_bits(frame_id, 11), 0, 0, 0, *_bits(len(data), 4)]
    for byte in data:
        head += _bits(byte, 8)
    stuffed_part = head + _bits(_crc15(head), 15)
    return len(_stuff(stuffed_part)) + 1 + 2 + 7 + 3  # CRC delim, ACK, EOF, intermission


def test_design_section_1_figures() -> None:
    assert frame_bits(8, worst_case=False).nominal_bits == 111
    assert frame_bits(8).nominal_bits == 135
    one_mbit = BusTiming(1_000_000)
    assert 3900 < max_rate_hz(one_mbit, 1.0) < 4100  # "about 4 kHz at 100 % bus load"
    assert 2500 < max_rate_hz(one_mbit, 0.7) < 2900  # "~2.6 kHz at a healthy 70 %"
    assert max_rate_hz(one_mbit, 1.0) < 5000  # 5 kHz needs CAN FD …
    assert max_rate_hz(BusTiming(1_000_000, fd=True, data_bitrate=5_000_000), 0.7) > 5000  # … which has it


@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_real_frames_lie_between_the_best_and_worst_case(frame_id: int, data: bytes) -> None:
    n = _classic_frame_length(frame_id, data)
    assert frame_bits(len(data), worst_case=False).nominal_bits <= n <= frame_bits(len(data)).nominal_bits


def test_the_worst_case_stuffing_count_is_reached_by_alternating_runs() -> None:
    # 5 equal bits, then runs of 4 that each continue the stuff bit before them: one stuff bit per
    # 4 bits after the first 5, the count the worst case assumes
    pattern = [0] * 5 + [1, 1, 1, 1, 0, 0, 0, 0] * 30
    for length in range(1, 200):
        bits = pattern[:length]
        assert len(_stuff(bits)) - length == (length - 1) // 4, length


def test_can_fd_frames() -> None:
    eight = frame_bits(8, fd=True)
    assert eight.nominal_bits == 17 + 4 + 13  # arbitration + its stuff bits + tail
    assert frame_bits(16, fd=True).data_bits < frame_bits(20, fd=True).data_bits - 32  # CRC-21 from 20 B
    assert busload.fd_payload_bytes(9) == 12
    # a CAN FD tick at 1/5 Mbit/s takes under half the wire time of a classic one at 1 Mbit/s
    fd = BusTiming(1_000_000, fd=True, data_bitrate=5_000_000)
    assert busload.tick_time_s(fd) < 0.5 * busload.tick_time_s(BusTiming(1_000_000))


def test_bus_load_adds_up() -> None:
    timing = BusTiming(500_000)
    per_tick = (frame_bits(8).nominal_bits + frame_bits(6).nominal_bits) / 500_000
    assert bus_load(400.0, timing, heartbeat_hz=0.0) == 400.0 * per_tick
    assert bus_load(1000.0, timing) > bus_load(1000.0, timing, heartbeat_hz=0.0)


def test_docs_table_is_the_functions_output() -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "can.md").read_text(encoding="utf-8")
    assert busload.bus_load_table_markdown() in doc
