"""The CAN/serial DAQ link (``[can]``): python-can interface, bus timing, frame ids, watchdog."""

from __future__ import annotations

from pydantic import model_validator

from labd.core.section import Section, q


class CanFrameIdsConfig(Section):
    """11-bit frame identifiers (the defaults are those of the shipped ``hw/can/daq.dbc``)."""

    fault: int = q(0x080, "11-bit CAN id of DAQ_FAULT", ge=0, le=0x7FF)
    sample: int = q(0x100, "11-bit CAN id of DAQ_SAMPLE", ge=0, le=0x7FF)
    command: int = q(0x110, "11-bit CAN id of HOST_COMMAND", ge=0, le=0x7FF)
    status: int = q(0x300, "11-bit CAN id of DAQ_STATUS (heartbeat)", ge=0, le=0x7FF)
    config: int = q(0x400, "11-bit CAN id of HOST_CONFIG", ge=0, le=0x7FF)
    config_ack: int = q(0x410, "11-bit CAN id of DAQ_CONFIG_ACK", ge=0, le=0x7FF)
    ping: int = q(0x7E0, "11-bit CAN id of HOST_PING", ge=0, le=0x7FF)
    pong: int = q(0x7E8, "11-bit CAN id of DAQ_PONG", ge=0, le=0x7FF)

    @model_validator(mode="after")
    def _distinct(self) -> CanFrameIdsConfig:
        values = self.model_dump()
        if len(set(values.values())) != len(values):
            raise ValueError(f"frame ids must be distinct, got {values}")
        return self


class CanConfig(Section):
    """How labd reaches the DAQ board (and how ``labd daq-emulator`` listens)."""

    interface: str = q(
        "udp_multicast", "python-can interface name (socketcan, pcan, kvaser, slcan, serial, udp_multicast …)"
    )
    channel: str = q(
        "239.74.163.2", "python-can channel (can0, PCAN_USBBUS1, /dev/ttyACM0, a multicast group)"
    )
    bitrate: int = q(1_000_000, "bit/s, nominal (arbitration) bit rate", gt=0, le=1_000_000)
    fd: bool = q(False, "bool: CAN FD frames with bit-rate switch")
    data_bitrate: int = q(5_000_000, "bit/s, CAN FD data-phase bit rate", gt=0, le=12_000_000)
    options: dict[str, str | int | float | bool] = q(
        {}, "extra keyword arguments for can.Bus (e.g. port for udp_multicast, sleep_after_open for slcan)"
    )
    ids: CanFrameIdsConfig = CanFrameIdsConfig()
    receive_timeout_ticks: int = q(3, "ticks without a sample frame before the host faults", ge=1, le=1000)
    receive_timeout_min_s: float = q(
        0.0, "seconds: floor of the receive timeout (for a host that cannot keep tight timing)", ge=0, le=10
    )
    watchdog_ticks: int = q(
        3, "ticks without a valid command before the DAQ zeroes and latches", ge=1, le=255
    )
    handshake_timeout_s: float = q(
        1.0, "seconds to wait for the DAQ's answer to a configuration frame", gt=0, le=60
    )
    heartbeat_hz: int = q(10, "Hz, DAQ_STATUS rate (0 = off)", ge=0, le=255)
    max_bus_load: float = q(
        0.7, "fraction of the bus the tick's two frames may use (sets the backend's max rate)", gt=0, le=1
    )
