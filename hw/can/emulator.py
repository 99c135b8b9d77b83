"""The DAQ emulator's firmware: the simulated cart behind a real python-can bus, as the board behaves.

It runs on its own clock (absolute host deadlines) in its own process. Every tick it applies the held
output, advances the simulated plant one period (``hw.sim.SimBackend`` on its simulated clock), and
sends a DAQ_SAMPLE. Between ticks it takes frames off the bus the way the firmware's receive interrupt
would:

- HOST_COMMAND with a good CRC, no flag bit but arm, and a sequence number 1..N ahead of the last
  accepted one sets the output; a bad CRC, a wrong length, an unknown flag bit, a repeated or
  out-of-window sequence number is ignored and counted (BAD_FRAME on the next sample, counters in
  DAQ_STATUS and in the exit summary);
- the watchdog: armed and no valid command for more than ``watchdog_ticks`` ticks → output 0 V,
  fault latched (DAQ_FAULT sent once, FAULT|WATCHDOG on every sample) until the host re-arms with an
  arm bit 0 → 1 edge;
- HOST_CONFIG is checked field by field against what the DAQ and its plant can do before anything
  changes: refused while armed, for a period or watchdog out of range, an on-blocks mode the plant
  cannot do or an unknown flag bit (the ack says why; nothing changes). Else it disarms (0 V), clears
  a latched fault, sets the tick period, watchdog window and on-blocks mode and restarts the simulated
  plant at ``sim.initial``. HOST_PING is answered at once.

``labd daq-emulator`` (the application's command line) runs it; :mod:`hw.can.harness` starts that
command as a child process for tests and the bench.
"""

from __future__ import annotations

import gc
import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from types import FrameType
from typing import Any, TextIO

import can

from hw.base import Backend, BackendSetup, StatusFlags
from hw.can import protocol as proto
from hw.can.backend import frame_ids, open_bus
from hw.can.config import CanConfig
from labd.core.errors import ConfigError

MAX_RATE_HZ = 20000.0
NOTES_PER_S = 20
_PASS_THROUGH = StatusFlags.SATURATED | StatusFlags.STUCK | StatusFlags.ON_BLOCKS


@dataclass
class EmulatorStats:
    """What the emulated firmware counted (printed as JSON when the emulator stops)."""

    ticks: int = 0
    commands_applied: int = 0
    late_commands: int = 0  # armed ticks without a fresh command though the host had a period
    rushed_ticks: int = 0  # armed ticks without one after a catch-up gave the host less than that
    bad_crc: int = 0
    rejected_seq: int = 0
    bad_frames: int = 0  # unknown ids or wrong lengths
    watchdog_trips: int = 0
    configs: int = 0
    configs_refused: int = 0  # answered with a refusal, nothing changed
    pings: int = 0
    tx_dropped: int = 0
    missed_deadlines: int = 0  # the emulator itself woke more than a period late
    max_lateness_us: float = 0.0


class DaqEmulator:
    """The firmware's state machine around a simulated plant. ``run()`` until :meth:`stop`."""

    def __init__(
        self,
        setup: BackendSetup,
        bus: can.BusABC,
        *,
        plant: Backend | None = None,
        log: TextIO | None = None,
    ) -> None:
        """The firmware on ``bus`` with the link of ``setup.can``; the plant is the simulator of
        ``setup.rig`` with ``setup.sim`` (or ``plant``), ticking at ``setup.period_s`` until configured.
        """
        self.cfg = setup.can
        self.bus = bus
        self.ids = frame_ids(self.cfg)
        self._own_ids = self.ids.daq_to_host()
        self._fd = self.cfg.fd
        self.log = log
        if plant is None:
            from hw.sim_base import open_sim

            sim_config = setup.sim.model_copy(deep=True)
            sim_config.clock = "simulated"  # the emulator's loop is the clock
            plant = open_sim(setup.rig, sim_config, period_s=setup.period_s)
        self.plant = plant
        self.period_s = setup.period_s
        self.watchdog_ticks = self.cfg.watchdog_ticks
        self.heartbeat_hz = self.cfg.heartbeat_hz
        self.on_blocks = False
        self.stats = EmulatorStats()
        self.state = proto.DaqState.IDLE
        self.fault_code = proto.FaultCode.NONE
        self.output_volts = 0.0
        self._last_cmd_seq: int | None = None
        self._rearm_allowed = False  # a command with Arm 0 arrived since the fault latched
        self._ticks_since_command = 0
        self._fresh_command = False
        self._bad_frame_pending = False
        self._seq = 0
        self._last_sample_ns = 0
        self._status_counter = 0
        self._fault_counter = 0
        self._heartbeat_every = 0
        self._stop = threading.Event()
        self._note_window_start = 0.0
        self._notes_in_window = 0
        self._notes_suppressed = 0
        self._restart_plant()

    # --- lifecycle -------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def run(self, on_tick: Callable[[DaqEmulator], None] | None = None) -> EmulatorStats:
        """Stream samples on the emulator's clock until :meth:`stop` (or ``on_tick`` stops it)."""
        period_ns = round(self.period_s * 1e9)
        deadline = time.perf_counter_ns()
        while not self._stop.is_set():
            # take frames off the bus until the next tick is due
            while True:
                remaining_ns = deadline - time.perf_counter_ns()
                if remaining_ns <= 0:
                    break
                msg = self._recv(remaining_ns * 1e-9)
                if msg is not None and self._on_frame(msg):
                    period_ns = round(self.period_s * 1e9)
                    deadline = time.perf_counter_ns() + period_ns
            if self.poll():
                period_ns = round(self.period_s * 1e9)
            now_ns = time.perf_counter_ns()
            lateness_ns = now_ns - deadline
            self.stats.max_lateness_us = max(self.stats.max_lateness_us, lateness_ns / 1e3)
            if lateness_ns > period_ns:
                self.stats.missed_deadlines += 1
                if lateness_ns > 2 * period_ns:
                    # Firmware never runs late; an emulator descheduled by its host does. A stall of
                    # up to two periods is caught up; a longer one stretches time (the deadlines are
                    # re-anchored) rather than burst the missed ticks, which would starve the
                    # watchdog of commands the host had no chance to send. The plant still advances
                    # one period per tick.
                    deadline = now_ns
            self.tick()
            if on_tick is not None:
                on_tick(self)
            deadline += period_ns
        return self.stats

    def close(self) -> None:
        try:
            self.plant.close()
        finally:
            self.bus.shutdown()

    def poll(self) -> bool:
        """Handle every frame already received; True when one of them changed the tick period."""
        reconfigured = False
        while (msg := self._recv(0.0)) is not None:
            reconfigured |= self._on_frame(msg)
        return reconfigured

    def _recv(self, timeout_s: float) -> can.Message | None:
        """The next frame, or None; what the interface cannot even parse is garbage, not a crash."""
        try:
            return self.bus.recv(timeout=timeout_s)
        except (can.CanOperationError, ValueError, IndexError) as err:
            # e.g. a datagram on the udp_multicast port that is not a python-can frame
            self._garbage(f"unparsable frame ({err})")
            return None

    # --- one tick --------------------------------------------------------------------------------
    def tick(self) -> None:
        """Watchdog, apply the held output for one period, send the sample (and the heartbeat)."""
        st = self.stats
        now_ns = time.perf_counter_ns()
        if self.state is proto.DaqState.ARMED:
            if not self._fresh_command:
                # late only if the host had (nearly) a whole period since the previous sample
                if now_ns - self._last_sample_ns >= 0.75 * self.period_s * 1e9:
                    st.late_commands += 1
                else:
                    st.rushed_ticks += 1
            self._ticks_since_command += 1
            if self._ticks_since_command > self.watchdog_ticks:
                self._latch(proto.FaultCode.WATCHDOG)
                st.watchdog_trips += 1
        self._fresh_command = False
        volts = self.output_volts if self.state is proto.DaqState.ARMED else 0.0
        self.plant.write((volts,))
        sample = self.plant.read()
        status = StatusFlags(sample.status) & _PASS_THROUGH
        if self.state is proto.DaqState.ARMED:
            status |= StatusFlags.ARMED
        elif self.state is proto.DaqState.FAULT:
            status |= StatusFlags.FAULT
            if self.fault_code is proto.FaultCode.WATCHDOG:
                status |= StatusFlags.WATCHDOG
        if self._bad_frame_pending:
            status |= StatusFlags.BAD_FRAME
            self._bad_frame_pending = False
        self._send(
            self.ids.sample,
            proto.pack_sample(self.ids.sample, self._seq, int(status), sample.counts[0], sample.counts[1]),
        )
        self._seq = (self._seq + 1) & 0xFF
        self._last_sample_ns = now_ns
        st.ticks += 1
        if self._heartbeat_every and st.ticks % self._heartbeat_every == 0:
            self._send_status()

    # --- frames ----------------------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> bool:
        """Handle one received frame; True when it reconfigured the tick period."""
        frame_id = msg.arbitration_id
        data = msg.data
        ids = self.ids
        if frame_id in self._own_ids or msg.is_error_frame or msg.is_remote_frame:
            return False  # our own frames (some interfaces echo them) or bus errors
        if frame_id == ids.command:
            if len(data) != proto.COMMAND_DLC:
                self._garbage(f"command of length {len(data)}")
            elif not proto.crc_ok(frame_id, data):
                self._bad_crc("command")
            elif unknown := proto.command_flags(data) & ~proto.COMMAND_FLAGS_KNOWN:
                self._garbage(f"command with unknown flag bits {unknown:#04x}")  # from a newer host?
            else:
                self._on_command(*proto.unpack_command(data))
            return False
        if frame_id == ids.config:
            if len(data) != proto.CONFIG_DLC:
                self._garbage(f"config of length {len(data)}")
                return False
            if not proto.crc_ok(frame_id, data):
                self._bad_crc("config")
                return False
            counter, period_us, watchdog_ticks, _, hb = proto.unpack_config(data)
            return self._on_config(counter, period_us, watchdog_ticks, proto.config_flags(data), hb)
        if frame_id == ids.ping:
            if len(data) == proto.PING_DLC and proto.crc_ok(frame_id, data):
                counter, token = proto.unpack_ping(data)
                self.stats.pings += 1
                self._send(ids.pong, proto.pack_ping(ids.pong, counter, token))
            else:
                self._bad_crc("ping")
            return False
        self._garbage(f"unknown id {frame_id:#05x}")
        return False

    def _on_command(self, seq: int, arm: bool, volts: float, sample_seq: int) -> None:
        if self._last_cmd_seq is not None:
            delta = proto.seq_delta(seq, self._last_cmd_seq)
            if delta == 0 or delta > self.watchdog_ticks:
                # a repeat, a replay or a frame from far out of order: never drives the output
                self.stats.rejected_seq += 1
                self._bad_frame_pending = True
                self._note(f"command seq {seq} rejected (last accepted {self._last_cmd_seq})")
                return
        self._last_cmd_seq = seq
        if self.state is proto.DaqState.FAULT:
            if not arm:
                self._rearm_allowed = True
                return
            if not self._rearm_allowed:
                return  # latched: only an arm-bit edge 0 → 1 re-arms
            self._rearm_allowed = False
            self.fault_code = proto.FaultCode.NONE
            self.state = proto.DaqState.IDLE
        if not arm:
            self.state = proto.DaqState.IDLE
            self.output_volts = 0.0
            return
        self.state = proto.DaqState.ARMED
        self.output_volts = volts
        self._ticks_since_command = 0
        self.stats.commands_applied += 1
        if sample_seq == (self._seq - 1) & 0xFF:
            self._fresh_command = True

    def _on_config(self, counter: int, period_us: int, watchdog_ticks: int, flags: int, hb: int) -> bool:
        """Apply a HOST_CONFIG, or refuse it and change nothing; answered either way."""
        ids = self.ids
        result, why = self._config_refusal(period_us, watchdog_ticks, flags)
        if result is not proto.ConfigResult.OK:
            # the ack carries what stays in force
            in_force_us = round(self.period_s * 1e6)
            self._send(
                ids.config_ack,
                proto.pack_config_ack(ids.config_ack, counter, in_force_us, self.watchdog_ticks, result),
            )
            self.stats.configs_refused += 1
            self._note(f"config refused ({result.name.lower()}): {why}")
            return False
        # a (re)starting host: the output goes to 0 V and stays there until the host arms; a latched
        # fault is cleared by this explicit request (the host resets its own latch on arm())
        self.state = proto.DaqState.IDLE
        self.fault_code = proto.FaultCode.NONE
        self._rearm_allowed = False
        self.output_volts = 0.0
        self.period_s = period_us * 1e-6
        self.watchdog_ticks = watchdog_ticks
        self.on_blocks = bool(flags & proto.CONFIG_FLAG_ON_BLOCKS)
        self.heartbeat_hz = hb
        self._last_cmd_seq = None  # a (re)started host counts its commands afresh
        self.stats.configs += 1
        self._restart_plant()
        ack = proto.pack_config_ack(ids.config_ack, counter, period_us, watchdog_ticks, result)
        self._send(ids.config_ack, ack)
        self._note(f"configured: {1 / self.period_s:g} Hz, watchdog {watchdog_ticks} ticks")
        return True

    def _config_refusal(
        self, period_us: int, watchdog_ticks: int, flags: int
    ) -> tuple[proto.ConfigResult, str]:
        """Why a HOST_CONFIG cannot be honoured (OK and "" if it can), from every field, before any change."""
        if self.state is proto.DaqState.ARMED:
            # a config frame mid-run (a second host, a forged frame) must not restart the plant under
            # a live output; the host disarms before it configures
            return proto.ConfigResult.REFUSED_WHILE_ARMED, "the output is armed"
        if watchdog_ticks < 1:
            return proto.ConfigResult.RATE_OUT_OF_RANGE, "watchdog 0 ticks"
        if period_us < 1e6 / MAX_RATE_HZ:
            return proto.ConfigResult.RATE_OUT_OF_RANGE, f"period {period_us} µs < {1e6 / MAX_RATE_HZ:g} µs"
        try:
            self.plant.check_configure(period_s=period_us * 1e-6)
        except ConfigError as err:
            return proto.ConfigResult.RATE_OUT_OF_RANGE, str(err)
        if unknown := flags & ~proto.CONFIG_FLAGS_KNOWN:
            return proto.ConfigResult.NOT_SUPPORTED, f"unknown flag bits {unknown:#04x}"
        if flags & proto.CONFIG_FLAG_ON_BLOCKS:
            try:
                self.plant.check_configure(period_s=period_us * 1e-6, on_blocks=True)
            except ConfigError as err:
                return proto.ConfigResult.NOT_SUPPORTED, str(err)
        return proto.ConfigResult.OK, ""

    def _restart_plant(self) -> None:
        self.plant.disarm()
        self.plant.configure(period_s=self.period_s, on_blocks=self.on_blocks)
        self.plant.arm()  # the plant's own lifecycle; the DAQ's output stage is self.state
        rate_hz = 1.0 / self.period_s
        self._heartbeat_every = max(1, round(rate_hz / self.heartbeat_hz)) if self.heartbeat_hz else 0
        self.output_volts = 0.0
        # firmware has no collector pauses: what exists now (the plant, its kernels, the imports) is
        # moved out of the collector's reach, so a later full collection scans only what ticks leave
        gc.collect()
        gc.freeze()

    # --- helpers ---------------------------------------------------------------------------------
    def _latch(self, code: proto.FaultCode) -> None:
        self.state = proto.DaqState.FAULT
        self.fault_code = code
        self.output_volts = 0.0
        self._rearm_allowed = False
        self._fault_counter = (self._fault_counter + 1) & 0xFF
        self._send(self.ids.fault, proto.pack_fault(self.ids.fault, self._fault_counter, int(code)))
        self._send_status()
        self._note(f"fault latched: {code.name.lower()} (output 0 V until re-armed)")

    def _send_status(self) -> None:
        self._status_counter = (self._status_counter + 1) & 0xFF
        st = self.stats
        status = proto.DaqStatus(
            self._status_counter,
            int(self.state),
            int(self.fault_code),
            st.bad_crc,
            st.rejected_seq,
            st.late_commands,
        )
        self._send(self.ids.status, proto.pack_status(self.ids.status, status))

    def _send(self, frame_id: int, data: bytearray) -> None:
        msg = can.Message(
            arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=self._fd, bitrate_switch=self._fd
        )
        try:
            self.bus.send(msg)
        except can.CanError:
            self.stats.tx_dropped += 1  # as a board whose transmit mailbox is full: drop, count, go on

    def _bad_crc(self, what: str) -> None:
        self.stats.bad_crc += 1
        self._bad_frame_pending = True
        self._note(f"{what} frame with a bad CRC ignored")

    def _garbage(self, what: str) -> None:
        self.stats.bad_frames += 1
        self._bad_frame_pending = True
        self._note(f"{what} ignored")

    def _note(self, text: str) -> None:
        """A line on the log, at most NOTES_PER_S a second (a flood of garbage must not stall the tick)."""
        if self.log is None:
            return
        now = time.monotonic()
        if now - self._note_window_start >= 1.0:
            if self._notes_suppressed:
                print(f"daq-emulator: … {self._notes_suppressed} more notes", file=self.log, flush=True)
            self._note_window_start, self._notes_in_window, self._notes_suppressed = now, 0, 0
        if self._notes_in_window >= NOTES_PER_S:
            self._notes_suppressed += 1
            return
        self._notes_in_window += 1
        print(f"daq-emulator: {text}", file=self.log, flush=True)


def open_emulator_bus(cfg: CanConfig) -> tuple[can.BusABC, str]:
    """The emulator's end of the link, and the channel the host should open.

    ``interface = "slcan"`` makes the emulator the adapter: ``channel = "pty"`` creates a
    pseudo-terminal pair (the host opens the printed slave path); any other channel is a serial port
    the emulator opens itself (e.g. a null-modem cable to the lab PC). Other interfaces join the bus
    as a node.
    """
    if cfg.interface == "slcan":
        from hw.can.slcan_device import SlcanDeviceBus, open_pty

        if cfg.channel == "pty":
            master, slave, path = open_pty()
            return SlcanDeviceBus(master, channel=path, keep_open=(slave,)), path
        import serial  # type: ignore[import-untyped]

        device, _, baud = cfg.channel.partition("@")
        try:
            port = serial.Serial(device, baudrate=int(baud or 115200), timeout=0)
        except (serial.SerialException, ValueError) as err:
            raise ConfigError(f"can.channel: cannot open serial port {cfg.channel!r}: {err}") from err
        return SlcanDeviceBus(port.fileno(), channel=device), cfg.channel
    return open_bus(cfg, who="daq-emulator"), cfg.channel


def run_emulator(setup: BackendSetup, *, out: TextIO = sys.stdout, log: TextIO = sys.stderr) -> EmulatorStats:
    """Run until SIGINT/SIGTERM; print a ``ready`` JSON line first and the counters last."""
    bus, channel = open_emulator_bus(setup.can)
    emulator = DaqEmulator(setup, bus, log=log)

    def _stop(signum: int, frame: FrameType | None) -> None:
        emulator.stop()

    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        from hw.sim import warm_up_kernel

        warm_up_kernel()  # compile or load the simulator's kernel before the first tick is due
        gc.collect()
        gc.freeze()  # as at each plant restart: no full collection rescans the start-up's objects
        ready: dict[str, Any] = {
            "event": "ready",
            "interface": setup.can.interface,
            "channel": channel,
            "rate_hz": 1.0 / emulator.period_s,
            "watchdog_ticks": emulator.watchdog_ticks,
        }
        print(json.dumps(ready), file=out, flush=True)
        stats = emulator.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if isinstance(bus, can.BusABC) and hasattr(bus, "tx_dropped"):
            emulator.stats.tx_dropped += int(bus.tx_dropped)
        emulator.close()
    print(json.dumps({"event": "stopped", **asdict(stats)}), file=out, flush=True)
    return stats
