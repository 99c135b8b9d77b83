"""The ``can`` backend against the DAQ emulator in its own process, over a real python-can bus
(``udp_multicast`` on a private group and port): faults, the firmware watchdog, forged frames, and
traffic recorded by python-can's own logger decoded with cantools against the shipped DBC."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from hw.base import StatusFlags
from hw.can import protocol as proto
from hw.can.backend import CanBackend
from hw.can.harness import EmulatorProcess, private_udp_link, set_args
from hw.registry import open_backend
from labd.config import LabConfig, backend_setup, load_config
from labd.core.errors import ConfigError, HardwareError, LabTimeoutError, ProtocolError

IDS = proto.FrameIds()
PERIOD_S = 1 / 400
# a loaded 2-core test machine stalls processes for tens of ms; the tests that are not about the
# watchdog or the receive timeout give both ends room for that
TOLERANT = ["can.receive_timeout_min_s=0.25", "can.watchdog_ticks=80"]
Shared = tuple[list[str], EmulatorProcess]


@pytest.fixture
def link() -> list[str]:
    return private_udp_link()


@pytest.fixture
def emulator(link: list[str]) -> Iterator[EmulatorProcess]:
    """A fresh emulator, for tests that read its counters."""
    with EmulatorProcess(set_args(link)) as emu:
        yield emu


@pytest.fixture(scope="module")
def shared() -> Iterator[Shared]:
    """One emulator for the tests of the host's own checks (each configures it afresh)."""
    link = private_udp_link()
    with EmulatorProcess(set_args(link)) as emu:
        yield link, emu


def _config(link: list[str], *extra: str) -> LabConfig:
    return load_config(None, [*link, *extra])


def _raw_bus(link: list[str]) -> can.BusABC:
    cfg = _config(link).can
    return can.Bus(interface="udp_multicast", channel=cfg.channel, port=cfg.options["port"], fd=cfg.fd)


def _next_frame(bus: can.BusABC, frame_id: int, timeout_s: float = 2.0) -> can.Message:
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        msg = bus.recv(remaining)
        if msg is not None and msg.arbitration_id == frame_id:
            return msg
    raise AssertionError(f"no frame {frame_id:#x} within {timeout_s} s")


def _send(bus: can.BusABC, frame_id: int, data: bytes | bytearray) -> None:
    bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))


# --- configure-time errors --------------------------------------------------------------------------
def test_an_unknown_python_can_interface_is_a_config_error() -> None:
    cfg = load_config(None, ['can.interface="nosuchbus"'])
    with pytest.raises(ConfigError, match=r"can.interface: 'nosuchbus' is not a python-can interface.*slcan"):
        open_backend("can", backend_setup(cfg))


def test_an_unreachable_channel_is_a_clear_hardware_error() -> None:
    cfg = load_config(None, ['can.interface="slcan"', 'can.channel="/dev/no-such-adapter"'])
    with pytest.raises(HardwareError, match=r"cannot open slcan channel '/dev/no-such-adapter'"):
        CanBackend.from_setup(backend_setup(cfg))


def test_no_daq_on_the_bus_fails_at_configure(link: list[str]) -> None:
    with CanBackend.from_setup(backend_setup(_config(link, "can.handshake_timeout_s=0.3"))) as backend:
        t0 = time.monotonic()
        with pytest.raises(LabTimeoutError, match="no DAQ answered the configuration frame"):
            backend.configure(period_s=PERIOD_S)
        assert time.monotonic() - t0 < 2.0


def test_safety_max_volts_beyond_the_frame_is_refused_before_the_bus_opens() -> None:
    with pytest.raises(ConfigError, match=r"safety.max_volts"):
        CanBackend.from_setup(backend_setup(load_config(None, ["safety.max_volts=40"])))


def test_max_rate_comes_from_the_bus_physics(link: list[str]) -> None:
    with CanBackend.from_setup(backend_setup(_config(link))) as classic:
        assert 2500 < classic.max_rate_hz < 2900  # 1 Mbit/s classic at 70 % load
        with pytest.raises(ConfigError, match="above what this backend can pace"):
            classic.configure(period_s=1 / 5000)
    with CanBackend.from_setup(backend_setup(_config(link, "can.fd=true", "can.data_bitrate=5000000"))) as fd:
        assert fd.max_rate_hz > 5000


# --- the firmware --------------------------------------------------------------------------------
@pytest.mark.realtime  # a 30 ms window the host must keep, and a count of reads paced by the host clock
def test_the_watchdog_zeroes_and_latches_when_the_host_stops_sending(
    link: list[str], emulator: EmulatorProcess
) -> None:
    # 100 Hz: the default 3-tick window is 30 ms, which a loaded test machine can keep
    with CanBackend.from_setup(backend_setup(_config(link, "can.receive_timeout_min_s=0.25"))) as backend:
        assert backend.cfg.watchdog_ticks == 3  # the default
        backend.configure(period_s=0.01)
        backend.arm()
        for _ in range(5):
            s = backend.read()
            backend.write(3.0)
        assert s.status & StatusFlags.ARMED and s.counts[0] > 0  # 3 V moved the cart
        reads_before_fault = 0
        with pytest.raises(HardwareError, match="the DAQ latched a fault: watchdog"):
            while reads_before_fault < 50:
                backend.read()  # the host stops sending commands
                reads_before_fault += 1
        assert 2 <= reads_before_fault <= 5  # the DAQ counts 3 ticks, then trips
        after = [backend.read() for _ in range(100)]
        assert all(s.status & StatusFlags.WATCHDOG and s.status & StatusFlags.FAULT for s in after)
        assert not any(s.status & StatusFlags.ARMED for s in after)
        # 0 V: friction has stopped the cart well within the first half second
        assert len({s.counts[0] for s in after[50:]}) == 1
        # latched: commands with the arm bit do not drive it until re-armed (0 → 1 edge)
        backend.disarm()
        backend.arm()
        for _ in range(5):
            s = backend.read()
            backend.write(0.0)
        assert s.status & StatusFlags.ARMED and not s.status & StatusFlags.FAULT
    stats = emulator.stop()
    assert stats["watchdog_trips"] == 1


def test_close_disarms_the_daq(link: list[str], emulator: EmulatorProcess) -> None:
    with _raw_bus(link) as spy:
        backend = CanBackend.from_setup(backend_setup(_config(link, *TOLERANT)))
        backend.configure(period_s=PERIOD_S)
        backend.arm()
        for _ in range(50):
            backend.read()
            backend.write(2.0)
        backend.close()
        backend.close()  # idempotent
        last = _next_frame(spy, IDS.command)
        quiet_until = time.monotonic() + 0.2
        while (remaining := quiet_until - time.monotonic()) > 0:
            msg = spy.recv(remaining)
            if msg is not None and msg.arbitration_id == IDS.command:
                last = msg
        _, arm, volts, _ = proto.unpack_command(last.data)
        assert not arm and volts == 0.0
        _, status, _, _ = proto.unpack_sample(_next_frame(spy, IDS.sample).data)
        assert not status & StatusFlags.ARMED and not status & StatusFlags.FAULT
    assert emulator.stop()["watchdog_trips"] == 0  # disarmed by the host, not by its watchdog


# --- the host's faults ---------------------------------------------------------------------------
def _armed(link: list[str], *extra: str, period_s: float = PERIOD_S) -> CanBackend:
    backend = CanBackend.from_setup(backend_setup(_config(link, *extra)))
    backend.configure(period_s=period_s)
    backend.arm()
    for _ in range(10):
        backend.read()
        backend.write(0.5)
    return backend


def _zero_command_follows(spy: can.BusABC) -> None:
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        msg = _next_frame(spy, IDS.command)
        _, arm, volts, _ = proto.unpack_command(msg.data)
        if not arm and volts == 0.0:
            return
    raise AssertionError("no 0 V disarm command after the fault")


def test_a_sample_with_a_bad_crc_latches_a_fault_and_commands_0_v(shared: Shared) -> None:
    link, _ = shared
    with _raw_bus(link) as spy, _armed(link, *TOLERANT) as backend:
        bad = proto.pack_sample(IDS.sample, 0, 0, 0, 0)
        bad[3] ^= 0x01
        _send(spy, IDS.sample, bad)
        with pytest.raises(ProtocolError, match="failed its CRC"):
            for _ in range(20):
                backend.read()
                backend.write(0.5)
        _zero_command_follows(spy)
        assert backend.fault.startswith("bad_sample")
        s = backend.read()
        backend.write(0.5)  # latched: goes out as 0 V with the arm bit clear
        assert s.status & StatusFlags.FAULT
        assert backend.counters["bad_crc"] == 1


def test_a_sample_sequence_gap_latches_a_fault(shared: Shared) -> None:
    link, _ = shared
    with _raw_bus(link) as spy, _armed(link, *TOLERANT) as backend:
        s = backend.read()
        _send(spy, IDS.sample, proto.pack_sample(IDS.sample, (s.seq + 77) & 0xFF, 1, 0, 0))
        with pytest.raises(ProtocolError, match="sample sequence gap"):
            for _ in range(20):
                backend.read()
                backend.write(0.5)
        _zero_command_follows(spy)
        assert backend.counters["seq_gaps"] == 1


@pytest.mark.realtime  # the 30 ms timeout is measured by the host clock
def test_a_daq_that_stops_sending_faults_within_3_ticks(shared: Shared) -> None:
    link, emulator = shared
    # 100 Hz, the default 3-tick timeout (30 ms), the watchdog widened so that only the host faults
    with _raw_bus(link) as spy, _armed(link, "can.watchdog_ticks=80", period_s=0.01) as backend:
        assert backend.cfg.receive_timeout_ticks == 3 and backend.cfg.receive_timeout_min_s == 0
        os.kill(emulator.proc.pid, signal.SIGSTOP)
        try:
            t0 = time.perf_counter()
            with pytest.raises(LabTimeoutError, match=r"no sample from the DAQ within 30.0 ms \(3 ticks\)"):
                for _ in range(10):
                    backend.read()
            elapsed = time.perf_counter() - t0
        finally:
            os.kill(emulator.proc.pid, signal.SIGCONT)
        assert 0.03 <= elapsed < 0.3
        _zero_command_follows(spy)
        assert backend.counters["timeouts"] == 1


def test_garbage_on_the_bus_is_counted_flagged_and_never_acted_on(shared: Shared) -> None:
    link, _ = shared
    with _raw_bus(link) as spy, _armed(link, *TOLERANT) as backend:
        _send(spy, 0x555, b"\x01\x02\x03")  # an id nobody uses
        bad_status = proto.pack_status(IDS.status, proto.DaqStatus(1, 2, 1, 0, 0, 0))
        bad_status[0] ^= 0xFF
        _send(spy, IDS.status, bad_status)  # a heartbeat with a bad CRC claiming a fault
        _send(spy, IDS.fault, b"\x00\x01")  # a fault frame of the wrong length
        flagged = 0
        for _ in range(60):
            s = backend.read()
            flagged += bool(s.status & StatusFlags.BAD_FRAME)
            backend.write(0.5)
        assert backend.fault == ""
        assert backend.counters["bad_frames"] == 3
        assert flagged >= 1 and s.status & StatusFlags.ARMED
        events = backend.pop_events()
        assert [e[0] for e in events] == ["can.bad_frame"] * 3
        assert {e[1]["id"] for e in events} == {0x555, IDS.status, IDS.fault}


# --- python-can's logger and the DBC -----------------------------------------------------------------
def test_traffic_recorded_by_python_cans_logger_decodes_with_the_dbc(shared: Shared, tmp_path: Path) -> None:
    link, _ = shared
    cfg = _config(link).can
    path = tmp_path / "traffic.asc"
    logger = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "udp_multicast", "-c", cfg.channel,
         "--bus-kwargs", f"port={cfg.options['port']}", "-f", str(path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert logger.stdout is not None
        started = ""
        while "Can Logger" not in started:  # printed once its bus is open
            line = logger.stdout.readline()
            assert line, f"can.logger did not start: {started}"
            started += line
        written = []
        with CanBackend.from_setup(backend_setup(_config(link, *TOLERANT))) as backend:
            backend.configure(period_s=PERIOD_S)
            backend.arm()
            received = []
            for k in range(200):
                received.append(backend.read())
                volts = round(0.01 * k - 1.0, 3)
                backend.write(volts)
                written.append(volts)
        time.sleep(0.2)
    finally:
        logger.send_signal(signal.SIGINT)  # its way to close the file (conftest: never ignored)
        try:
            logger.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            logger.kill()
            logger.communicate()
            raise
    db = proto.load_dbc()
    decoded: dict[str, list[dict[str, object]]] = {}
    for msg in can.LogReader(str(path)):
        data = bytes(msg.data)
        assert proto.crc_ok(msg.arbitration_id, data)
        name = db.get_message_by_frame_id(msg.arbitration_id).name
        decoded.setdefault(name, []).append(db.decode_message(msg.arbitration_id, data))
    assert {"HOST_CONFIG", "DAQ_CONFIG_ACK", "DAQ_SAMPLE", "HOST_COMMAND", "DAQ_STATUS"} <= decoded.keys()
    volts_on_wire = [float(d["Volts"]) for d in decoded["HOST_COMMAND"] if d["Arm"] == 1]
    assert volts_on_wire[: len(written)] == pytest.approx(written, abs=1e-9)
    assert volts_on_wire[len(written) :] == [0.0]  # disarm: 0 V, then the arm bit clears
    cart_on_wire = [d["CartCounts"] for d in decoded["DAQ_SAMPLE"]]
    got = [s.counts[0] for s in received]
    start = next(i for i in range(len(cart_on_wire)) if cart_on_wire[i : i + len(got)] == got)
    assert start >= 0
    seqs = [int(d["Seq"]) for d in decoded["DAQ_SAMPLE"]]
    assert all((b - a) & 0xFF == 1 for a, b in itertools.pairwise(seqs))


def test_can_fd_carries_the_same_frames_with_bit_rate_switch() -> None:
    link = [*private_udp_link(), "can.fd=true", "can.data_bitrate=5000000"]
    with EmulatorProcess(set_args(link)) as emulator, _raw_bus(link) as spy:
        with CanBackend.from_setup(backend_setup(_config(link, *TOLERANT))) as backend:
            assert backend.max_rate_hz > 5000
            backend.configure(period_s=PERIOD_S)
            backend.arm()
            for _ in range(200):
                s = backend.read()
                backend.write(1.0)
            assert s.status & StatusFlags.ARMED and s.counts[0] > 0
            frames = [_next_frame(spy, IDS.command) for _ in range(20)]
        frames += [_next_frame(spy, IDS.sample) for _ in range(20)]
        assert frames and all(m.is_fd and m.bitrate_switch for m in frames)
        assert emulator.stop()["commands_applied"] >= 190  # the last ones may meet the SIGTERM
