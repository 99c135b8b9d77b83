"""A second sender on the bus, and a DAQ that does not do what it is asked: the ``can`` backend and the
DAQ emulator in its own process over ``udp_multicast``, with frames forged by other nodes on that bus.

CAN has no sender authentication: the tests show what each end still notices (docs/can.md).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from hw.base import StatusFlags
from hw.can import protocol as proto
from hw.can.backend import CanBackend
from hw.can.harness import EmulatorProcess, private_udp_link, set_args
from labd.config import LabConfig, backend_setup, load_config
from labd.core.errors import HardwareError, ProtocolError

IDS = proto.FrameIds()
PERIOD_S = 1 / 400
# both ends share a loaded 2-core test machine: room for a descheduled process (not what this is about)
TOLERANT = ["can.receive_timeout_min_s=0.25", "can.watchdog_ticks=80"]


@pytest.fixture
def link() -> list[str]:
    return private_udp_link()


@pytest.fixture
def emulator(link: list[str]) -> Iterator[EmulatorProcess]:
    with EmulatorProcess(set_args(link)) as emu:
        yield emu


def _config(link: list[str], *extra: str) -> LabConfig:
    return load_config(None, [*link, *extra])


def _node(link: list[str]) -> can.BusABC:
    """Another node on the link (a second host, a forger, a spy)."""
    cfg = _config(link).can
    return can.Bus(interface="udp_multicast", channel=cfg.channel, port=cfg.options["port"], fd=False)


def _send(bus: can.BusABC, frame_id: int, data: bytes | bytearray) -> None:
    bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))


def _next_frame(bus: can.BusABC, frame_id: int, timeout_s: float = 2.0) -> can.Message:
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        msg = bus.recv(remaining)
        if msg is not None and msg.arbitration_id == frame_id:
            return msg
    raise AssertionError(f"no frame {frame_id:#x} within {timeout_s} s")


def _armed(link: list[str], *extra: str) -> CanBackend:
    backend = CanBackend.from_setup(backend_setup(_config(link, *TOLERANT, *extra)))
    backend.configure(period_s=PERIOD_S)
    backend.arm()
    for _ in range(20):
        backend.read()
        backend.write(0.5)
    return backend


def _read_until_fault(backend: CanBackend, ticks: int = 200) -> Exception:
    for _ in range(ticks):
        try:
            backend.read()
            backend.write(0.5)
        except ProtocolError as err:
            return err
    raise AssertionError(f"no fault within {ticks} ticks; counters {backend.counters}")


def _zero_command_follows(spy: can.BusABC) -> None:
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        _, arm, volts, _ = proto.unpack_command(_next_frame(spy, IDS.command).data)
        if not arm and volts == 0.0:
            return
    raise AssertionError("no 0 V disarm command after the fault")


# --- the DAQ ----------------------------------------------------------------------------------------
def test_a_foreign_config_mid_run_is_refused_by_the_daq_and_faults_the_host(
    link: list[str], emulator: EmulatorProcess
) -> None:
    with _node(link) as spy, _armed(link) as backend:
        # another node widens the watchdog to 255 ticks in the middle of the run
        _send(spy, IDS.config, proto.pack_config(IDS.config, 77, 2500, 255, False, 10))
        err = _read_until_fault(backend)
        assert "HOST_CONFIG 0x400" in str(err) and "not sent by it" in str(err)
        assert backend.fault.startswith("foreign_frame") and backend.counters["foreign_frames"] == 1
        _zero_command_follows(spy)
        ack = _next_frame(spy, IDS.config_ack)
        # refused, and the ack says what stays in force: the host's 2.5 ms and 80 ticks
        assert proto.unpack_config_ack(ack.data)[:4] == (77, 2500, 80, proto.ConfigResult.REFUSED_WHILE_ARMED)
    # (a loaded machine may make either end resend, so the DAQ's counts are lower bounds)
    assert emulator.stop()["configs_refused"] >= 1


def test_forged_commands_never_move_the_cart(link: list[str], emulator: EmulatorProcess) -> None:
    """The firmware's own checks, with a plain python-can node as the host (the ``can`` backend would
    fault on the first forged frame, which is what the next tests are about)."""
    with _node(link) as host, _node(link) as forger:
        _send(host, IDS.config, proto.pack_config(IDS.config, 1, 2500, 80, False, 10))
        ack = _next_frame(host, IDS.config_ack)
        assert proto.unpack_config_ack(ack.data)[3] == proto.ConfigResult.OK
        seq, samples, flagged = 0, [], 0
        while len(samples) < 300:
            data = _next_frame(host, IDS.sample).data
            if not proto.crc_ok(IDS.sample, data):
                continue
            sample_seq, status, cart, pend = proto.unpack_sample(data)
            samples.append((status, cart, pend))
            flagged += bool(status & StatusFlags.BAD_FRAME)
            seq = (seq + 1) & 0xFF
            _send(host, IDS.command, proto.pack_command(IDS.command, seq, True, 0.0, sample_seq))
            # a replay of that frame with 10 V and a valid CRC (a repeated sequence number)
            _send(forger, IDS.command, proto.pack_command(IDS.command, seq, True, 10.0, sample_seq))
            # the next sequence number with 10 V, but a corrupted CRC
            bad = proto.pack_command(IDS.command, seq + 1, True, 10.0, sample_seq)
            bad[0] ^= 0x5A
            _send(forger, IDS.command, bad)
            # a valid CRC, -10 V, far out of the sequence window
            _send(forger, IDS.command, proto.pack_command(IDS.command, seq + 100, True, -10.0, sample_seq))
            # a command of the wrong length
            _send(forger, IDS.command, bytes(proto.pack_command(IDS.command, seq + 1, True, 10.0, 0))[:4])
        _send(host, IDS.command, proto.pack_command(IDS.command, (seq + 1) & 0xFF, False, 0.0, 0))
    assert all(status & StatusFlags.ARMED for status, _, _ in samples[20:])
    # 10 V is 50 N against 4 N of breakaway friction: one accepted frame would have moved the cart
    assert {(cart, pend) for _, cart, pend in samples} == {(0, 0)}
    assert flagged > 100  # the emulator reported what it ignored
    stats = emulator.stop()
    assert stats["bad_crc"] >= 290 and stats["rejected_seq"] >= 2 * 290 and stats["bad_frames"] >= 290
    assert stats["commands_applied"] >= 295


def test_a_datagram_that_is_no_can_frame_is_garbage_to_the_emulator(
    link: list[str], emulator: EmulatorProcess
) -> None:
    cfg = _config(link).can
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)  # this machine only
        raw.sendto(b"\xff" * 13, (cfg.channel, int(cfg.options["port"])))
    with CanBackend.from_setup(backend_setup(_config(link, *TOLERANT))) as backend:
        backend.configure(period_s=PERIOD_S)  # the emulator is still there to answer
        backend.arm()
        for _ in range(20):
            s = backend.read()
            backend.write(0.0)
        assert s.status & StatusFlags.ARMED
    assert emulator.stop()["bad_frames"] >= 1


# --- the host ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shared() -> Iterator[list[str]]:
    """One emulator for the host's own checks (each test configures it afresh)."""
    link = private_udp_link()
    with EmulatorProcess(set_args(link)):
        yield link


def test_a_forged_command_on_the_hosts_own_id_faults_the_host(shared: list[str]) -> None:
    with _node(shared) as forger, _armed(shared) as backend:
        # the next sequence number, a valid CRC: the DAQ cannot tell it from the host's own
        _send(forger, IDS.command, proto.pack_command(IDS.command, backend._cmd_seq + 1, True, 2.0, 0))
        err = _read_until_fault(backend)
        assert "HOST_COMMAND 0x110" in str(err) and "not sent by it" in str(err)
        assert backend.counters["foreign_frames"] == 1
        _zero_command_follows(forger)
        s = backend.read()
        backend.write(0.5)  # latched: goes out as 0 V with the arm bit clear
        assert s.status & StatusFlags.FAULT
        events = [e for e in backend.pop_events() if e[0] == "can.fault"]
        assert events and "HOST_COMMAND 0x110" in events[0][1]["message"]


def test_a_config_ack_the_host_did_not_ask_for_faults_the_host(shared: list[str]) -> None:
    with _node(shared) as forger, _armed(shared) as backend:
        _send(forger, IDS.config_ack, proto.pack_config_ack(IDS.config_ack, 200, 2500, 255, 0))
        err = _read_until_fault(backend)
        assert "DAQ_CONFIG_ACK 0x410" in str(err) and "answers no configuration" in str(err)
        assert backend.counters["unasked_acks"] == 1 and backend.fault.startswith("unasked_ack")
        _zero_command_follows(forger)


def test_the_hosts_own_frames_handed_back_by_the_interface_are_not_foreign(shared: list[str]) -> None:
    # udp_multicast hands every sender its own frames back: 400 ticks of them, no fault
    with _armed(shared) as backend:
        for _ in range(400):
            backend.read()
            backend.write(0.5)
        assert backend.fault == "" and backend.counters["foreign_frames"] == 0
        assert backend.counters["unasked_acks"] == 0


# --- a DAQ that does not do what it is asked ----------------------------------------------------------
def test_a_period_the_daq_cannot_run_is_refused_at_configure(
    link: list[str], emulator: EmulatorProcess
) -> None:
    with CanBackend.from_setup(backend_setup(_config(link, *TOLERANT))) as backend:
        # the frame carries up to 16.7 s; the emulated plant steps at most 10 s
        with pytest.raises(HardwareError, match=r"the DAQ refused period 12000000 µs: rate_out_of_range"):
            backend.configure(period_s=12.0)
        backend.configure(period_s=PERIOD_S)  # nothing changed on the DAQ: the next request passes
        backend.arm()
        for _ in range(20):
            s = backend.read()
            backend.write(0.0)
        assert s.status & StatusFlags.ARMED and backend.fault == ""
    stats = emulator.stop()
    assert stats["configs_refused"] >= 1 and stats["configs"] >= 1


def test_a_daq_armed_by_another_host_refuses_until_its_watchdog_trips(
    link: list[str], emulator: EmulatorProcess
) -> None:
    with _node(link) as other:
        # another host configured the DAQ (10 ms, a 255-tick = 2.55 s watchdog), armed it and went quiet
        _send(other, IDS.config, proto.pack_config(IDS.config, 9, 10_000, 255, False, 0))
        assert proto.unpack_config_ack(_next_frame(other, IDS.config_ack).data)[3] == proto.ConfigResult.OK
        _send(other, IDS.command, proto.pack_command(IDS.command, 1, True, 0.0, 0))
        t0 = time.monotonic()
        quick = backend_setup(_config(link, *TOLERANT, "can.handshake_timeout_s=0.3"))
        with CanBackend.from_setup(quick) as backend, pytest.raises(HardwareError, match="while_armed"):
            backend.configure(period_s=PERIOD_S)
        # resent until the DAQ's watchdog has zeroed and latched the abandoned output
        patient = backend_setup(_config(link, *TOLERANT, "can.handshake_timeout_s=10"))
        with CanBackend.from_setup(patient) as backend:
            backend.configure(period_s=PERIOD_S)
            assert time.monotonic() - t0 > 2.5  # not before 255 of the DAQ's 10 ms ticks had passed
            backend.arm()
            for _ in range(20):
                s = backend.read()
                backend.write(0.0)
            assert s.status & StatusFlags.ARMED and not s.status & StatusFlags.FAULT
            # the refusals that came back to its resends are answers it asked for, not a fault
            assert backend.fault == "" and backend.counters["unasked_acks"] == 0
    stats = emulator.stop()
    assert stats["watchdog_trips"] == 1 and stats["configs"] >= 2 and stats["configs_refused"] >= 2


class _LyingDaq:
    """A node that answers every HOST_CONFIG with its own counter but other values (a DAQ whose
    firmware clamps or misreads what it was asked): only such a node can send such an ack."""

    def __init__(self, link: list[str], *, period_offset_us: int = 0, watchdog_offset: int = 0) -> None:
        self.bus = _node(link)
        self._offsets = (period_offset_us, watchdog_offset)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._answer, name="lying-daq")
        self._thread.start()

    def _answer(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None or msg.arbitration_id != IDS.config or not proto.crc_ok(IDS.config, msg.data):
                continue
            counter, period_us, watchdog, _, _ = proto.unpack_config(msg.data)
            dp, dw = self._offsets
            ack = proto.pack_config_ack(IDS.config_ack, counter, period_us + dp, watchdog + dw, 0)
            _send(self.bus, IDS.config_ack, ack)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()


@pytest.mark.parametrize(
    ("offsets", "acked"),
    [((1, 0), "2501 µs / 80 ticks"), ((0, -77), "2500 µs / 3 ticks"), ((-500, 1), "2000 µs / 81 ticks")],
)
def test_a_daq_that_acks_another_period_or_watchdog_is_a_protocol_error(
    link: list[str], offsets: tuple[int, int], acked: str
) -> None:
    daq = _LyingDaq(link, period_offset_us=offsets[0], watchdog_offset=offsets[1])
    try:
        expected = rf"the DAQ acknowledged {acked}, not 2500 µs / 80 ticks"
        with (
            CanBackend.from_setup(backend_setup(_config(link, *TOLERANT))) as backend,
            pytest.raises(ProtocolError, match=expected),
        ):
            backend.configure(period_s=PERIOD_S)
    finally:
        daq.close()


class _SlowDaq:
    """A DAQ that answers each HOST_CONFIG 0.3 s late (so the host resends it once) and streams samples
    at 100 Hz: the answer to the resend arrives while the host reads samples."""

    def __init__(self, link: list[str]) -> None:
        self.bus = _node(link)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="slow-daq")
        self._thread.start()

    def _run(self) -> None:
        due: list[tuple[float, bytes]] = []
        seq, next_sample = 0, time.monotonic()
        while not self._stop.is_set():
            msg = self.bus.recv(0.002)
            now = time.monotonic()
            if msg is not None and msg.arbitration_id == IDS.config and proto.crc_ok(IDS.config, msg.data):
                counter, period_us, watchdog, _, _ = proto.unpack_config(msg.data)
                ack = proto.pack_config_ack(IDS.config_ack, counter, period_us, watchdog, 0)
                due.append((now + 0.3, bytes(ack)))
            for when, ack in [d for d in due if d[0] <= now]:
                _send(self.bus, IDS.config_ack, ack)
                due.remove((when, ack))
            if now >= next_sample:
                _send(self.bus, IDS.sample, proto.pack_sample(IDS.sample, seq, 0, 0, 0))
                seq, next_sample = (seq + 1) & 0xFF, now + 0.01

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()


def test_the_answer_to_a_resent_configuration_is_not_unasked_but_a_third_one_is(link: list[str]) -> None:
    daq = _SlowDaq(link)
    try:
        setup = backend_setup(_config(link, "can.receive_timeout_min_s=0.5", "can.heartbeat_hz=0"))
        with CanBackend.from_setup(setup) as backend, _node(link) as forger:
            backend.configure(period_s=0.01)  # sent, resent after 0.2 s, answered at 0.3 s
            for _ in range(60):  # the second answer comes about 0.2 s into these 0.6 s
                backend.read()
            assert backend.fault == "" and backend.counters["unasked_acks"] == 0
            # the same answer once more: nobody asked for it
            counter = backend._config_counter
            _send(forger, IDS.config_ack, proto.pack_config_ack(IDS.config_ack, counter, 10_000, 3, 0))
            with pytest.raises(ProtocolError, match="DAQ_CONFIG_ACK 0x410"):
                for _ in range(100):
                    backend.read()
            assert backend.counters["unasked_acks"] == 1
    finally:
        daq.close()


# --- through the loop ---------------------------------------------------------------------------------
def test_a_run_with_a_second_sender_ends_in_a_fault_naming_the_frame(link: list[str], tmp_path: Path) -> None:
    loose = ["can.watchdog_ticks=255", "can.receive_timeout_min_s=1.0"]
    with EmulatorProcess(set_args(link)) as emulator, _node(link) as forger:
        run = subprocess.Popen(
            [sys.executable, "-m", "labd.cli", "run", "trajectory", "--backend", "can", "--duration", "20",
             "--rate", "400",
             "--json", "--out", str(tmp_path / "run.mcap"), *set_args([*link, *loose])],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            # once the host drives the output, a second node sends one command on the host's id
            armed_commands, deadline = 0, time.monotonic() + 120
            while armed_commands < 200:
                msg = forger.recv(0.5)
                if run.poll() is not None or time.monotonic() > deadline:
                    run.kill()
                    raise AssertionError(f"the run did not get going: {run.communicate(timeout=30)}")
                if msg is not None and msg.arbitration_id == IDS.command:
                    data = msg.data
                    armed_commands += proto.unpack_command(data)[1]
            seq = proto.unpack_command(data)[0]
            _send(forger, IDS.command, proto.pack_command(IDS.command, seq + 1, True, 0.0, 0))
            out, err = run.communicate(timeout=60)
        finally:
            if run.poll() is None:
                run.kill()
                run.communicate()
        emulator.stop()
    summary: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    assert (summary["status"], summary["stop_reason"]) == ("failed", "hardware"), (summary, err)
    reasons = " ".join(str(f) for f in summary["faults"])
    assert "HOST_COMMAND 0x110" in reasons and "not sent by it" in reasons, summary["faults"]
    assert summary["ticks"] < 20 * 400  # ended by the fault, not by the trajectory
