"""The *adapter* side of the slcan (Lawicel) ASCII protocol, as a python-can bus.

python-can's ``slcan`` interface is the host side of a serial link to a CANable-style adapter. The DAQ
emulator sits on the other end of that link and must answer as the adapter does: ``O``/``C``/``S6``
get ``\\r``, ``tIIILDD…\\r`` lines are frames. :func:`open_pty` makes a pseudo-terminal pair whose
slave path the host opens with ``interface = "slcan"``; :class:`SlcanDeviceBus` speaks on the master.
Writes never block: when the host stops reading and the terminal buffer is full, frames are dropped
and counted, as a USB adapter drops them.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import time
import tty
from typing import Any

import can

_OK = b"\r"
_ERROR = b"\a"
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def open_pty() -> tuple[int, int, str]:
    """A raw pseudo-terminal pair: (master fd, slave fd, slave path)."""
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line editing: the host's pyserial expects a raw line
    return master, slave, os.ttyname(slave)


def _frame_line(msg: can.Message) -> bytes:
    if msg.is_fd:
        dlc = _FD_LENGTHS.index(len(msg.data)) if len(msg.data) in _FD_LENGTHS else 15
        kind = {(False, False): "d", (False, True): "b", (True, False): "D", (True, True): "B"}[
            (msg.is_extended_id, msg.bitrate_switch)
        ]
        width = 8 if msg.is_extended_id else 3
        head = f"{kind}{msg.arbitration_id:0{width}X}{dlc:X}"
    elif msg.is_extended_id:
        head = f"T{msg.arbitration_id:08X}{len(msg.data):d}"
    else:
        head = f"t{msg.arbitration_id:03X}{len(msg.data):d}"
    return (head + bytes(msg.data).hex().upper()).encode("ascii") + _OK


def parse_frame_line(line: bytes) -> can.Message | None:
    """A frame from one slcan line (without its ``\\r``), or None for a command line."""
    if not line:
        return None
    kind = chr(line[0])
    text = line.decode("ascii")
    if kind in "tT":
        n_id = 3 if kind == "t" else 8
        frame_id = int(text[1 : 1 + n_id], 16)
        dlc = int(text[1 + n_id], 16)
        data = bytes.fromhex(text[2 + n_id : 2 + n_id + 2 * dlc])
        if len(data) != dlc:
            raise ValueError(f"slcan line {text!r}: {len(data)} data bytes for DLC {dlc}")
        return can.Message(
            arbitration_id=frame_id, is_extended_id=kind == "T", data=data, timestamp=time.time()
        )
    if kind in "dDbB":
        n_id = 3 if kind in "db" else 8
        frame_id = int(text[1 : 1 + n_id], 16)
        length = _FD_LENGTHS[int(text[1 + n_id], 16)]
        data = bytes.fromhex(text[2 + n_id : 2 + n_id + 2 * length])
        if len(data) != length:
            raise ValueError(f"slcan line {text!r}: {len(data)} data bytes for length {length}")
        return can.Message(
            arbitration_id=frame_id,
            is_extended_id=kind in "DB",
            is_fd=True,
            bitrate_switch=kind in "bB",
            data=data,
            timestamp=time.time(),
        )
    return None


class SlcanDeviceBus(can.BusABC):
    """An slcan adapter's end of a serial line (a pty master or a serial port's file descriptor)."""

    def __init__(
        self, fd: int, *, channel: str = "slcan-device", keep_open: tuple[int, ...] = (), **kwargs: Any
    ) -> None:
        self._fd = fd
        self._keep_open = keep_open
        os.set_blocking(fd, False)
        self._buffer = bytearray()
        self._pending: list[can.Message] = []
        self.tx_dropped = 0
        self.bad_lines = 0
        self.host_open = False  # the host sent "O" (open channel)
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"slcan device on {channel}"

    def fileno(self) -> int:
        return self._fd

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        line = _frame_line(msg)
        try:
            written = os.write(self._fd, line)
        except BlockingIOError:
            self.tx_dropped += 1
            return
        except OSError as err:
            if err.errno == errno.EIO:  # nobody holds the other end yet
                self.tx_dropped += 1
                return
            raise can.CanOperationError(f"slcan device write failed: {err}") from err
        rest = line[written:]
        give_up = time.monotonic() + 0.2
        while rest and time.monotonic() < give_up:  # a partial line would garble the stream: finish it
            select.select([], [self._fd], [], 0.05)
            with contextlib.suppress(BlockingIOError):
                rest = rest[os.write(self._fd, rest) :]
        if rest:
            self.tx_dropped += 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._pending:
            return self._pending.pop(0), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._take_line()
            if msg is not None:
                return msg, False
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self._fd], [], [], remaining)
            if ready:
                try:
                    chunk = os.read(self._fd, 4096)
                except BlockingIOError:
                    chunk = b""
                except OSError as err:
                    if err.errno != errno.EIO:
                        raise can.CanOperationError(f"slcan device read failed: {err}") from err
                    chunk = b""  # the host closed its end; keep listening for the next one
                    time.sleep(min(remaining or 0.01, 0.01))
                self._buffer.extend(chunk)
                continue
            if remaining is not None and remaining <= 0:
                return None, False

    def _take_line(self) -> can.Message | None:
        while True:
            cut = -1
            for i, b in enumerate(self._buffer):
                if b in (0x0D, 0x07):
                    cut = i
                    break
            if cut < 0:
                return None
            line = bytes(self._buffer[:cut])
            del self._buffer[: cut + 1]
            try:
                msg = parse_frame_line(line)
            except ValueError:
                self.bad_lines += 1
                self._reply(_ERROR)
                continue
            if msg is not None:
                return msg
            self._answer_command(line)

    def _answer_command(self, line: bytes) -> None:
        if not line:
            return
        cmd = chr(line[0])
        if cmd in "OL":
            self.host_open = True
            self._reply(_OK)
        elif cmd == "C":
            self.host_open = False
            self._reply(_OK)
        elif cmd in "SsYMmFZQ":
            self._reply(_OK)
        elif cmd == "V":
            self._reply(b"V1013\r")
        elif cmd == "N":
            self._reply(b"NLABD\r")
        else:
            self.bad_lines += 1
            self._reply(_ERROR)

    def _reply(self, data: bytes) -> None:
        try:
            os.write(self._fd, data)
        except OSError:
            self.tx_dropped += 1

    def shutdown(self) -> None:
        super().shutdown()
        for fd in (self._fd, *self._keep_open):
            with contextlib.suppress(OSError):
                os.close(fd)
