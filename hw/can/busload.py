"""Bus physics: how many bits a frame takes on the wire, and what load a loop rate puts on the bus.

Counts follow ISO 11898-1 for base-format (11-bit id) data frames. Classic CAN: SOF, id, RTR, IDE, r0,
DLC, data and the 15-bit CRC are bit-stuffed (worst case one stuff bit per 4 bits after the first 5),
then CRC delimiter, ACK slot and delimiter, EOF and the 3-bit intermission are not. An 8-byte frame is
111–135 bits (docs/can.md). CAN FD with bit-rate switch: SOF … BRS and the tail from the CRC delimiter
on go at the nominal rate; ESI, DLC, data, the stuff count and the 17/21-bit CRC at the data rate,
with fixed stuff bits in the CRC field.

``python -m hw.can.busload`` prints the table in docs/can.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hw.can.protocol import COMMAND_DLC, SAMPLE_DLC, STATUS_DLC

CLASSIC_MAX_PAYLOAD = 8
FD_PAYLOADS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


@dataclass(frozen=True, slots=True)
class FrameBits:
    """Bits of one frame at the nominal rate and at the data rate (0 for classic CAN)."""

    nominal_bits: int
    data_bits: int = 0

    def time_s(self, bitrate: float, data_bitrate: float | None = None) -> float:
        rate = data_bitrate if data_bitrate is not None else bitrate
        return self.nominal_bits / bitrate + self.data_bits / rate


def _stuff_bits(stuffed_len: int, worst_case: bool) -> int:
    # worst case: after the first 5 equal bits a stuff bit, then one every 4 (the stuff bit starts
    # the next run of equal bits)
    return (stuffed_len - 1) // 4 if worst_case else 0


def fd_payload_bytes(n: int) -> int:
    """The CAN FD payload a frame of ``n`` bytes occupies (padded to the next valid DLC size)."""
    for size in FD_PAYLOADS:
        if n <= size:
            return size
    raise ValueError(f"{n} bytes do not fit a CAN FD frame (64 at most)")


def frame_bits(payload_bytes: int, *, fd: bool = False, worst_case: bool = True) -> FrameBits:
    """Bits on the wire of one base-format data frame, including the 3-bit intermission."""
    if fd:
        n = fd_payload_bytes(payload_bytes)
        arbitration = 17  # SOF, 11-bit id, RRS, IDE, FDF, res, BRS
        dynamic = arbitration + 5 + 8 * n  # … + ESI, DLC, data
        stuff_total = _stuff_bits(dynamic, worst_case)
        stuff_arbitration = _stuff_bits(arbitration, worst_case)
        crc_len = 17 if n <= 16 else 21
        fixed_stuff = 1 + (4 + crc_len - 1) // 4  # one before the stuff count, then one per 4 bits
        data_phase = 5 + 8 * n + (stuff_total - stuff_arbitration) + 4 + crc_len + fixed_stuff
        tail = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission
        return FrameBits(arbitration + stuff_arbitration + tail, data_phase)
    if not 0 <= payload_bytes <= CLASSIC_MAX_PAYLOAD:
        raise ValueError(f"{payload_bytes} bytes do not fit a classic CAN frame (8 at most)")
    stuffed = 1 + 11 + 1 + 1 + 1 + 4 + 8 * payload_bytes + 15  # SOF … CRC
    tail = 1 + 1 + 1 + 7 + 3
    return FrameBits(stuffed + _stuff_bits(stuffed, worst_case) + tail)


@dataclass(frozen=True, slots=True)
class BusTiming:
    """A bus's bit rates: classic (``fd`` False) or CAN FD with bit-rate switch."""

    bitrate: float
    fd: bool = False
    data_bitrate: float | None = None

    @property
    def label(self) -> str:
        if self.fd:
            return f"CAN FD {_rate(self.bitrate)}/{_rate(self.data_bitrate or self.bitrate)}"
        return f"classic {_rate(self.bitrate)}"

    def frame_time_s(self, payload_bytes: int, worst_case: bool = True) -> float:
        bits = frame_bits(payload_bytes, fd=self.fd, worst_case=worst_case)
        return bits.time_s(self.bitrate, self.data_bitrate if self.fd else None)


def tick_time_s(timing: BusTiming, worst_case: bool = True) -> float:
    """Wire time of one tick: a DAQ_SAMPLE and a HOST_COMMAND."""
    return timing.frame_time_s(SAMPLE_DLC, worst_case) + timing.frame_time_s(COMMAND_DLC, worst_case)


def bus_load(rate_hz: float, timing: BusTiming, heartbeat_hz: float = 10.0, worst_case: bool = True) -> float:
    """Fraction of the bus a loop at ``rate_hz`` uses (1.0 = saturated), heartbeat included."""
    return rate_hz * tick_time_s(timing, worst_case) + heartbeat_hz * timing.frame_time_s(
        STATUS_DLC, worst_case
    )


def max_rate_hz(
    timing: BusTiming, max_load: float = 1.0, heartbeat_hz: float = 10.0, worst_case: bool = True
) -> float:
    """The highest loop rate whose frames fit in ``max_load`` of the bus."""
    spare = max_load - heartbeat_hz * timing.frame_time_s(STATUS_DLC, worst_case)
    return max(spare, 0.0) / tick_time_s(timing, worst_case)


TABLE_RATES_HZ = (400.0, 1000.0, 2000.0, 5000.0)
TABLE_BUSES = (
    BusTiming(500_000),
    BusTiming(1_000_000),
    BusTiming(500_000, fd=True, data_bitrate=2_000_000),
    BusTiming(1_000_000, fd=True, data_bitrate=5_000_000),
)


def bus_load_table_markdown(
    rates_hz: tuple[float, ...] = TABLE_RATES_HZ, buses: tuple[BusTiming, ...] = TABLE_BUSES
) -> str:
    """The docs' bus-load table: worst-case (best-case) load per bus and loop rate, heartbeat included."""
    head = "| loop rate | " + " | ".join(b.label for b in buses) + " |"
    rule = "|---|" + "---|" * len(buses)
    rows = [head, rule]
    for rate in rates_hz:
        cells = []
        for b in buses:
            worst = bus_load(rate, b)
            best = bus_load(rate, b, worst_case=False)
            verdict = "" if worst <= 0.7 else (" (over 70 %)" if worst <= 1.0 else " **impossible**")
            # worst case rounded up, so that a load just over 100 % never prints as 100 %
            cells.append(f"{math.ceil(100 * worst - 1e-9):.0f} % ({100 * best:.0f} %){verdict}")
        rows.append(f"| {rate:.0f} Hz | " + " | ".join(cells) + " |")
    rows.append(
        "| max rate at 70 % / 100 % | "
        + " | ".join(f"{max_rate_hz(b, 0.7):.0f} / {max_rate_hz(b, 1.0):.0f} Hz" for b in buses)
        + " |"
    )
    return "\n".join(rows)


def _rate(bps: float) -> str:
    return f"{bps / 1e6:g} Mbit/s" if bps >= 1e6 else f"{bps / 1e3:g} kbit/s"


if __name__ == "__main__":
    print(bus_load_table_markdown())
