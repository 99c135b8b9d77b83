"""Backend ``can``: the DAQ board behind a python-can bus (any adapter python-can supports).

The DAQ's clock paces the loop: :meth:`read` blocks until the board's next DAQ_SAMPLE frame. A bad
CRC on a sample, a sequence gap, a missing sample (no frame within ``can.receive_timeout_ticks``) or a
DAQ_FAULT frame latches a fault: the backend commands 0 V with the arm bit clear at once, raises
(ProtocolError, LabTimeoutError or HardwareError) and from then on sends only 0 V until it is armed
again. So does a second sender: a frame on one of the host's own ids that this host did not send (a
forged command, another host's config) or a config ack it did not ask for. Frames that are not the
protocol's (unknown id, wrong length, a bad CRC on a rare frame) are garbage: counted, flagged
BAD_FRAME on the next sample and kept as events, never acted on.
"""

from __future__ import annotations

import collections
import itertools
import math
import time
from collections.abc import Sequence
from typing import Any, NoReturn, Self

import can

from hw.base import Backend, BackendSetup, Clock, Sample, StatusFlags
from hw.can import busload
from hw.can import protocol as proto
from hw.can.config import CanConfig
from labd.core.errors import ConfigError, HardwareError, LabTimeoutError, ProtocolError
from rigs.config import RigConfig
from rigs.registry import rig_class

_FAULT_NAMES = {int(c): c.name.lower() for c in proto.FaultCode}
MAX_EVENTS = 1000
CONFIG_RESEND_S = 0.2
#: frames sent that an interface may still hand back (udp_multicast does); older ones are forgotten
ECHO_MEMORY = 64


def frame_ids(cfg: CanConfig) -> proto.FrameIds:
    return proto.FrameIds(**cfg.ids.model_dump())


def bus_timing(cfg: CanConfig) -> busload.BusTiming:
    return busload.BusTiming(cfg.bitrate, fd=cfg.fd, data_bitrate=cfg.data_bitrate if cfg.fd else None)


def open_bus(cfg: CanConfig, *, who: str = "can") -> can.BusABC:
    """A python-can bus from the ``[can]`` config, with errors that say which setting is wrong."""
    interface = cfg.interface
    if interface not in can.interfaces.VALID_INTERFACES:
        raise ConfigError(
            f"can.interface: {interface!r} is not a python-can interface; known: "
            + ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        )
    kwargs: dict[str, Any] = {"bitrate": cfg.bitrate, **cfg.options}
    if cfg.fd:
        kwargs.update(fd=True, data_bitrate=cfg.data_bitrate)
    elif interface == "udp_multicast":
        kwargs.setdefault("fd", False)
    try:
        return can.Bus(interface=interface, channel=cfg.channel, **kwargs)
    except can.CanInterfaceNotImplementedError as err:
        raise ConfigError(f"can.interface: {interface!r} cannot be used here: {err}") from err
    except (can.CanError, OSError, ValueError, TypeError) as err:
        raise HardwareError(f"{who}: cannot open {interface} channel {cfg.channel!r}: {err}") from err


def check_rig_fits(rig_name: str) -> None:
    """The DAQ's frames carry two quadrature encoders and one DAQ voltage (docs/can.md): refuse other rigs."""
    cls = rig_class(rig_name)
    kinds = [s.kind for s in cls.sensors]
    units = [u.unit for u in cls.inputs]
    if kinds != ["encoder", "encoder"] or units != ["V"]:
        raise ConfigError(
            f"backend 'can': rig {rig_name} has sensors {kinds} and inputs {units}; the DAQ protocol "
            "(hw/can/daq.dbc) carries two encoders and one DAQ voltage (docs/can.md): use backend 'sim'"
        )


class CanBackend(Backend):
    """The lab's DAQ board over CAN (or python-can's serial framings), paced by the DAQ's clock."""

    name = "can"
    supports_on_blocks = True  # the board does not care; the emulator locks its simulated pendulum

    def __init__(self, rig: RigConfig, can_config: CanConfig, *, period_s: float, max_volts: float) -> None:
        """The link of ``can_config`` (``[can]``) to the DAQ of rig ``rig``; ``max_volts`` is the safety
        clamp the command frame must be able to carry.
        """
        super().__init__(period_s=period_s)
        self.cfg = can_config
        check_rig_fits(rig.model)
        if max_volts > proto.VOLTS_MAX:
            raise ConfigError(
                f"safety.max_volts: {max_volts} is beyond what the command frame carries "
                f"(±{proto.VOLTS_MAX} V)"
            )
        self.ids = frame_ids(self.cfg)
        self.timing = bus_timing(self.cfg)
        self._own_ids = self.ids.host_to_daq()
        self._frame_names = {v: k for k, v in self.ids.by_message().items()}
        self._sent: collections.deque[tuple[int, bytes]] = collections.deque(maxlen=ECHO_MEMORY)
        # the last two configuration requests: counter → [answers still due, period µs, watchdog
        # ticks]; each frame sent (resends too) may be answered once
        self._requests: dict[int, list[int]] = {}
        self._bus = open_bus(self.cfg)
        self._fd = self.cfg.fd
        self._cmd_seq = 0
        self._config_counter = 0
        self._ping_counter = 0
        self._ping_tokens = itertools.count(1)
        self._expect_first = True
        self._last_seq8 = 0
        self._ext_seq = 0
        self._first_ext_seq = 0
        self._pend_counts = 0
        self._last_seq_sent = 0
        self._bad_frame_pending = False
        self._tx_armed = False  # the next command carries the arm bit
        #: the latched fault ("" = none); cleared only by arm()
        self.fault = ""
        #: wrap-free counters the loop can log (see :meth:`pop_events` for the events themselves)
        self.counters: dict[str, int] = {
            "samples": 0,
            "bad_frames": 0,
            "bad_crc": 0,
            "seq_gaps": 0,
            "timeouts": 0,
            "daq_faults": 0,
            "foreign_frames": 0,  # frames on the host's own ids that it did not send
            "unasked_acks": 0,  # config acks it did not ask for
        }
        self._events: list[tuple[str, dict[str, Any]]] = []
        #: the DAQ's last heartbeat, and host monotonic time (ns) of the last sample frame
        self.daq_status: proto.DaqStatus | None = None
        self.last_sample_rx_ns = 0

    @classmethod
    def from_setup(cls, setup: BackendSetup) -> Self:
        return cls(setup.rig, setup.can, period_s=setup.period_s, max_volts=setup.max_volts)

    # --- Backend ---------------------------------------------------------------------------------
    @property
    def clock(self) -> Clock:
        return Clock.DAQ

    @property
    def max_rate_hz(self) -> float:
        """What one sample and one command frame per tick allow at ``can.max_bus_load``."""
        return busload.max_rate_hz(self.timing, self.cfg.max_bus_load, float(self.cfg.heartbeat_hz))

    def _configure(self, period_s: float, on_blocks: bool) -> None:
        period_us = round(period_s * 1e6)
        if not 1 <= period_us <= proto.PERIOD_US_MAX:
            raise ConfigError(f"can: period {period_s!r} s cannot be sent to the DAQ (1 µs … 16.7 s)")
        self._config_counter = (self._config_counter + 1) & 0xFF
        counter = self._config_counter
        frame = proto.pack_config(
            self.ids.config, counter, period_us, self.cfg.watchdog_ticks, on_blocks, self.cfg.heartbeat_hz
        )
        self._drain()
        previous = (counter - 1) & 0xFF
        self._requests = {c: r for c, r in self._requests.items() if c == previous}
        request = self._requests[counter] = [0, period_us, self.cfg.watchdog_ticks]
        deadline = time.monotonic() + self.cfg.handshake_timeout_s
        resend_at = 0.0
        refused_while_armed = False
        while True:
            now = time.monotonic()
            remaining = deadline - now
            if now >= resend_at and remaining > 0:
                # resent until answered: a frame can be lost (an adapter's or a socket's full queue)
                self._send(self.ids.config, frame)
                request[0] += 1
                resend_at = now + CONFIG_RESEND_S
            if remaining <= 0:
                if refused_while_armed:
                    raise HardwareError(
                        f"can: the DAQ refused period {period_us} µs for {self.cfg.handshake_timeout_s} s: "
                        "refused_while_armed (its output is live: another host is driving it?)"
                    )
                raise LabTimeoutError(
                    f"can: no DAQ answered the configuration frame on {self.cfg.interface} channel "
                    f"{self.cfg.channel!r} within {self.cfg.handshake_timeout_s} s "
                    "(board powered? bus terminated? `labd daq-emulator` running with the same [can] ids?)"
                )
            msg = self._recv(min(remaining, max(resend_at - now, 0.0)))
            if msg is None or msg.arbitration_id != self.ids.config_ack:
                if msg is not None and msg.arbitration_id in self._own_ids:
                    self._take_echo(msg)
                continue
            data = msg.data
            if len(data) != proto.CONFIG_DLC or not proto.crc_ok(msg.arbitration_id, data):
                self._garbage("bad config ack", msg)
                continue
            ack_counter, ack_period_us, ack_wd, result, _fw = proto.unpack_config_ack(data)
            if ack_counter != counter:
                if not self._owed_ack(msg):
                    self._unasked_ack(msg)  # another host configures this DAQ
                continue
            request[0] -= 1
            if result == proto.ConfigResult.REFUSED_WHILE_ARMED:
                # armed by a host that is gone: its watchdog zeroes and latches it, then a resend passes
                refused_while_armed = True
                continue
            break
        if result != proto.ConfigResult.OK:
            names = {int(r): r.name.lower() for r in proto.ConfigResult}
            reason = names.get(result, str(result))
            raise HardwareError(f"can: the DAQ refused period {period_us} µs: {reason}")
        if ack_period_us != period_us or ack_wd != self.cfg.watchdog_ticks:
            raise ProtocolError(
                f"can: the DAQ acknowledged {ack_period_us} µs / {ack_wd} ticks, "
                f"not {period_us} µs / {self.cfg.watchdog_ticks} ticks"
            )
        self._expect_first = True
        self.period_s = period_s

    def _arm(self) -> None:
        # A clear arm bit first: after a latched DAQ fault only a rising edge re-arms the board.
        self.fault = ""
        self._tx_armed = False
        self._send_command(0.0)
        self._tx_armed = True  # the first write() carries the arm bit, so the DAQ watchdog starts then

    def _disarm(self) -> None:
        self._tx_armed = False
        self._send_command(0.0)

    def _write(self, command: Sequence[float]) -> None:
        volts = command[0]
        if self.fault or not self._tx_armed:
            self._send_command(0.0)
            return
        if not math.isfinite(volts) or abs(volts) > proto.VOLTS_MAX:
            self._latch("command", f"{volts!r} V cannot be sent (±{proto.VOLTS_MAX} V)")
            raise HardwareError(f"can: refused to send {volts!r} V; 0 V commanded")
        self._send_command(volts)

    def _read(self) -> Sample:
        timeout_s = max(self.cfg.receive_timeout_ticks * self.period_s, self.cfg.receive_timeout_min_s)
        deadline = time.monotonic() + timeout_s
        ids = self.ids
        while True:
            remaining = deadline - time.monotonic()
            msg = self._recv(remaining) if remaining > 0 else self._recv(0.0)
            if msg is None:
                if remaining > 0:
                    continue
                self.counters["timeouts"] += 1
                self._expect_first = True
                self._latch("timeout", f"no sample frame within {timeout_s * 1e3:.1f} ms")
                raise LabTimeoutError(
                    f"can: no sample from the DAQ within {timeout_s * 1e3:.1f} ms "
                    f"({self.cfg.receive_timeout_ticks} ticks); 0 V commanded"
                )
            frame_id = msg.arbitration_id
            data = msg.data
            if frame_id == ids.sample:
                return self._on_sample(data)
            if frame_id in self._own_ids:
                if self._take_echo(msg):
                    continue  # our own frame, handed back by the interface
                self._foreign(msg)
            if frame_id == ids.fault and len(data) == proto.FAULT_DLC and proto.crc_ok(frame_id, data):
                _, code, detail = proto.unpack_fault(data)
                self.counters["daq_faults"] += 1
                name = _FAULT_NAMES.get(code, str(code))
                self._latch("daq_fault", f"the DAQ reports fault {name} (detail {detail})")
                raise HardwareError(f"can: the DAQ latched a fault: {name}; 0 V commanded")
            if frame_id == ids.status and len(data) == proto.STATUS_DLC and proto.crc_ok(frame_id, data):
                self.daq_status = proto.unpack_status(data)
                continue
            if frame_id == ids.config_ack and len(data) == proto.CONFIG_DLC and proto.crc_ok(frame_id, data):
                if self._owed_ack(msg):
                    continue  # the answer to a resend of this host's last configuration frame
                self._unasked_ack(msg)
            if frame_id == ids.pong and len(data) == proto.PING_DLC:
                continue  # a late answer to an earlier ping
            self._garbage("unexpected frame", msg)

    def _close(self) -> None:
        try:
            self._tx_armed = False
            self._send_command(0.0)
        except HardwareError:
            pass  # the bus is already gone; the DAQ's watchdog zeroes the output by itself
        finally:
            self._bus.shutdown()

    # --- what the loop and the bench may use -----------------------------------------------------
    def pop_events(self) -> list[tuple[str, dict[str, Any]]]:
        """Events since the last call (bad frames, faults) as (kind, payload) for ``/events``."""
        out, self._events = self._events, []
        return out

    def ping(self, timeout_s: float = 0.5) -> float:
        """Round trip host → DAQ → host of a HOST_PING / DAQ_PONG pair, in seconds (not during a run)."""
        token = next(self._ping_tokens) & 0xFFFFFFFF
        self._ping_counter = (self._ping_counter + 1) & 0xFF
        frame = proto.pack_ping(self.ids.ping, self._ping_counter, token)
        t0 = time.perf_counter()
        self._send(self.ids.ping, frame)
        deadline = t0 + timeout_s
        while (remaining := deadline - time.perf_counter()) > 0:
            msg = self._recv(remaining)
            if msg is None or msg.arbitration_id != self.ids.pong or len(msg.data) != proto.PING_DLC:
                continue
            if proto.crc_ok(msg.arbitration_id, msg.data) and proto.unpack_ping(msg.data)[1] == token:
                self._expect_first = True  # samples went by unread
                return time.perf_counter() - t0
        raise LabTimeoutError(f"can: no answer to ping within {timeout_s} s")

    # --- internals -------------------------------------------------------------------------------
    def _on_sample(self, data: bytearray) -> Sample:
        rx_ns = time.perf_counter_ns()
        if len(data) != proto.SAMPLE_DLC or not proto.crc_ok(self.ids.sample, data):
            self.counters["bad_crc"] += 1
            self._expect_first = True
            self._latch("bad_sample", f"sample frame with bad CRC or length {len(data)}: {bytes(data).hex()}")
            raise ProtocolError(f"can: sample frame failed its CRC ({bytes(data).hex()}); 0 V commanded")
        seq8, status_bits, cart_counts, pend16 = proto.unpack_sample(data)
        if self._expect_first:
            self._expect_first = False
            self._ext_seq = self._first_ext_seq = seq8
            self._pend_counts = pend16
        else:
            delta = proto.seq_delta(seq8, self._last_seq8)
            self._ext_seq += delta
            self._pend_counts = proto.unwrap16(self._pend_counts, pend16)
            if delta != 1:
                self._last_seq8 = seq8
                self.counters["seq_gaps"] += 1
                self._latch("seq_gap", f"sample sequence jumped by {delta} (to {seq8})")
                raise ProtocolError(
                    f"can: sample sequence gap: expected {(self._last_seq8 - delta + 1) & 0xFF}, "
                    f"got {seq8}; 0 V commanded"
                )
        self._last_seq8 = seq8
        self.last_sample_rx_ns = rx_ns
        self.counters["samples"] += 1
        status = StatusFlags(status_bits)
        if self._bad_frame_pending:
            status |= StatusFlags.BAD_FRAME
            self._bad_frame_pending = False
        if self.fault:
            status |= StatusFlags.FAULT
        t_ns = round((self._ext_seq - self._first_ext_seq) * self.period_s * 1e9)
        return Sample(t_ns, self._ext_seq, (cart_counts, self._pend_counts), status)

    def _drain(self) -> None:
        """Drop what queued up while nobody read (samples of an idle rig); stale by now."""
        for _ in range(100_000):
            if self._recv(0.0) is None:
                break
        self._bad_frame_pending = False  # counted, but not charged to the run about to start

    def _send_command(self, volts: float) -> None:
        self._cmd_seq = (self._cmd_seq + 1) & 0xFF
        frame = proto.pack_command(
            self.ids.command, self._cmd_seq, self._tx_armed and not self.fault, volts, self._last_seq8
        )
        self._send(self.ids.command, frame)

    def _send(self, frame_id: int, data: bytearray) -> None:
        msg = can.Message(
            arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=self._fd, bitrate_switch=self._fd
        )
        self._sent.append((frame_id, bytes(data)))
        try:
            self._bus.send(msg)
        except (can.CanError, OSError) as err:
            raise HardwareError(f"can: cannot send frame {frame_id:#05x}: {err}") from err

    def _take_echo(self, msg: can.Message) -> bool:
        """True if ``msg`` is a frame this host sent, handed back once by its interface."""
        if not msg.is_rx:
            return True  # the interface says so itself
        try:
            self._sent.remove((msg.arbitration_id, bytes(msg.data)))
        except ValueError:
            return False
        return True

    def _describe(self, msg: can.Message) -> str:
        name = self._frame_names.get(msg.arbitration_id, "frame")
        return f"{name} {msg.arbitration_id:#05x} [{bytes(msg.data).hex()}]"

    def _foreign(self, msg: can.Message) -> NoReturn:
        """A frame on the host's own id that it did not send: a second sender on the bus is a fault."""
        self.counters["foreign_frames"] += 1
        what = self._describe(msg)
        self._latch("foreign_frame", f"{what} was not sent by this host")
        raise ProtocolError(
            f"can: {what} on this host's own id was not sent by it (a second sender?); 0 V commanded"
        )

    def _owed_ack(self, msg: can.Message) -> bool:
        """True for the answer to a resend of one of the last two configuration frames: a refusal
        (which changed nothing) or an OK with just what was asked (the same configuration again)."""
        counter, period_us, wd, result, _ = proto.unpack_config_ack(msg.data)
        request = self._requests.get(counter)
        if request is None or request[0] <= 0:
            return False
        if result == proto.ConfigResult.OK and [period_us, wd] != request[1:]:
            return False
        request[0] -= 1
        return True

    def _unasked_ack(self, msg: can.Message) -> NoReturn:
        """A config ack this host did not ask for: someone else reconfigured (or tried to) its DAQ."""
        self.counters["unasked_acks"] += 1
        what = self._describe(msg)
        self._latch("unasked_ack", f"{what} answers no request of this host")
        raise ProtocolError(
            f"can: {what} answers no configuration this host sent (a second sender?); 0 V commanded"
        )

    def _recv(self, timeout_s: float) -> can.Message | None:
        try:
            return self._bus.recv(timeout=timeout_s)
        except (ValueError, IndexError) as err:  # an interface that failed to parse a garbled line
            self.counters["bad_frames"] += 1
            self._bad_frame_pending = True
            self._event("can.bad_frame", {"why": f"unparsable: {err}", "count": self.counters["bad_frames"]})
            return None
        except (can.CanError, OSError) as err:
            raise HardwareError(f"can: receive failed on {self.cfg.interface}: {err}") from err

    def _latch(self, kind: str, message: str) -> None:
        """Latch a fault: 0 V with the arm bit clear goes out at once."""
        first = not self.fault
        if first:
            self.fault = f"{kind}: {message}"
        self._tx_armed = False
        self._event("can.fault", {"kind": kind, "message": message})
        try:
            self._send_command(0.0)
        except HardwareError as err:
            self._event("can.send_failed", {"message": str(err)})

    def _garbage(self, why: str, msg: can.Message) -> None:
        self.counters["bad_frames"] += 1
        self._bad_frame_pending = True
        payload = {"why": why, "id": msg.arbitration_id, "data": bytes(msg.data).hex()}
        self._event("can.bad_frame", {**payload, "count": self.counters["bad_frames"]})

    def _event(self, kind: str, payload: dict[str, Any]) -> None:
        if len(self._events) < MAX_EVENTS:
            self._events.append((kind, payload))
