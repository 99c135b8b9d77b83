"""Reading run logs: ``open_log(path) -> RunLog`` with the ticks as one numpy array.

The file is scanned record by record (the top level of an MCAP file is a handful of records per
chunk), chunks are decompressed and their ``/tick`` messages decoded in bulk: runs of messages in the
canonical fixed layout become a strided numpy view of the chunk and are copied field by field; any
other protobuf layout (another tool rewrote the file) goes through the official protobuf decoder.

A file that is not MCAP, not a labd log, or truncated (its writer was killed, or the disk filled) is a
:class:`LogError`; for a truncated file the message points to ``labd logs recover``, which uses
:func:`scan_file` to keep every complete chunk.
"""

from __future__ import annotations

import errno
import io
import json
import mmap
import os
import struct
import zlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Metadata, Schema

from labd.core.errors import LogError, UnsafeFileError
from labd.core.safefiles import open_file
from logs.mcapfile import EVENTS_TOPIC, MCAP_MAGIC, TICK_TOPIC
from logs.record import TickSchema, schema_from_fields
from logs.tickcodec import (
    TICK_SCHEMA_NAME,
    Fields,
    decode_fixed,
    decode_generic,
    fields_from_schema_data,
    message_size,
)

_REC_HEAD = struct.Struct("<BQ")
_MSG_FIXED = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, crc
_HEAD_DTYPE = np.dtype(
    {"names": ["op", "len", "chan"], "formats": ["u1", "<u8", "<u2"], "offsets": [0, 1, 9]}
)


@dataclass(frozen=True)
class LogEvent:
    """One ``/events`` message."""

    kind: str
    payload: dict[str, Any]
    tick: int
    t_ns: int
    wall_ns: int

    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9


@dataclass(frozen=True)
class ChunkRef:
    offset: int  # file offset of the chunk record
    length: int  # whole record, opcode included
    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data_offset: int  # file offset of the (compressed) records
    data_length: int


@dataclass
class LogScan:
    """What a linear pass over an MCAP file found, complete or not."""

    path: Path
    size: int
    root: Path | None = None  # the folder it was opened in (None: the folder its path names)
    ident: tuple[int, int] = (0, 0)  # (st_dev, st_ino): a re-open must find the same file
    library: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    chunks: list[ChunkRef] = field(default_factory=list)
    loose_messages: list[tuple[int, int, bytes]] = field(default_factory=list)  # channel, log_time, data
    complete: bool = False  # footer and closing magic present
    end_offset: int = 0  # end of the last complete record
    problem: str | None = None  # why the scan stopped before a footer

    def channel_id(self, topic: str) -> int | None:
        return next((c.id for c in self.channels.values() if c.topic == topic), None)

    @property
    def is_labd(self) -> bool:
        cid = self.channel_id(TICK_TOPIC)
        if cid is None:
            return False
        ch = self.channels[cid]
        schema = self.schemas.get(ch.schema_id)
        return ch.message_encoding == "protobuf" and schema is not None and schema.name == TICK_SCHEMA_NAME

    @property
    def tick_fields(self) -> Fields:
        """The /tick field list as the writer declared it in the file's schema record."""
        cid = self.channel_id(TICK_TOPIC)
        schema = self.schemas.get(self.channels[cid].schema_id) if cid is not None else None
        if schema is None:
            raise LogError(f"{self.path}: no /tick schema")
        return fields_from_schema_data(bytes(schema.data))


def _stream(body: bytes | memoryview) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(bytes(body)))


def scan_file(path: str | Path, *, root: str | Path | None = None) -> LogScan:
    """Walk the top-level records of an MCAP file, stopping cleanly at a truncation.

    The file must be a regular file, not a link, FIFO or device (``labd.core.safefiles``): inside ``root``
    with no link on any component below it when given, else in the folder its path names.
    Raises :class:`LogError` only when the file cannot be read or is not MCAP at all.
    """
    p = Path(path)
    f = _open(p, None if root is None else Path(root))
    with f:
        info = os.fstat(f.fileno())
        size = info.st_size
        if size < len(MCAP_MAGIC) or f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogError(f"{p} is not a labd log: it is not an MCAP file (no MCAP magic at its start)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            scan = _scan(p, memoryview(mm), size)
    scan.root = None if root is None else Path(root)
    scan.ident = (info.st_dev, info.st_ino)
    return scan


def _open(p: Path, root: Path | None) -> BinaryIO:
    """The log file, opened without following a link and without blocking on a FIFO."""
    try:
        fd = open_file(p, root=root)
    except UnsafeFileError as err:
        if err.errno == errno.ENOENT:
            raise LogError(f"{p}: no such file") from None
        raise LogError(f"{p} is not a readable log file: {err}") from err
    except OSError as err:
        raise LogError(f"cannot read {p}: {err.strerror or err}") from err
    return os.fdopen(fd, "rb")


def _scan(p: Path, buf: memoryview, size: int) -> LogScan:
    scan = LogScan(path=p, size=size)
    pos = len(MCAP_MAGIC)
    scan.end_offset = pos
    try:
        while True:
            if pos + 9 > size:
                scan.problem = f"the file ends inside a record header at byte {pos}" if pos < size else None
                break
            opcode, length = _REC_HEAD.unpack_from(buf, pos)
            body_at = pos + 9
            if body_at + length > size:
                scan.problem = (
                    f"the file ends inside a {_opname(opcode)} record at byte {pos} "
                    f"({body_at + length - size} bytes missing)"
                )
                break
            body = buf[body_at : body_at + length]
            if opcode == Opcode.HEADER:
                s = _stream(body)
                s.read_prefixed_string()
                scan.library = s.read_prefixed_string()
            elif opcode == Opcode.SCHEMA:
                schema = Schema.read(_stream(body))
                scan.schemas.setdefault(schema.id, schema)
            elif opcode == Opcode.CHANNEL:
                channel = Channel.read(_stream(body))
                scan.channels.setdefault(channel.id, channel)
            elif opcode == Opcode.METADATA:
                md = Metadata.read(_stream(body))
                scan.metadata.append((md.name, dict(md.metadata)))
            elif opcode == Opcode.ATTACHMENT:
                scan.attachments.append(Attachment.read(_stream(body)))
            elif opcode == Opcode.CHUNK:
                scan.chunks.append(_chunk_ref(buf, pos, length))
            elif opcode == Opcode.MESSAGE:
                chan, _, log_time, _ = _MSG_FIXED.unpack_from(body, 0)
                scan.loose_messages.append((chan, log_time, bytes(body[_MSG_FIXED.size :])))
            elif opcode == Opcode.FOOTER:
                end = body_at + length
                scan.end_offset = end
                scan.complete = bytes(buf[end : end + len(MCAP_MAGIC)]) == MCAP_MAGIC
                if not scan.complete:
                    scan.problem = "the footer is not followed by the closing MCAP magic"
                return scan
            elif opcode == 0 or opcode > 0x7F:
                scan.problem = f"invalid record opcode 0x{opcode:02x} at byte {pos}: the file is damaged"
                break
            pos = body_at + length
            scan.end_offset = pos
    except (struct.error, ValueError, UnicodeDecodeError) as err:
        scan.problem = f"a damaged record at byte {pos}: {err}"
    if scan.problem is None:
        scan.problem = "the file ends without a footer"
    return scan


def _chunk_ref(buf: memoryview, pos: int, length: int) -> ChunkRef:
    at = pos + 9
    start, end, usize, crc = _CHUNK_HEAD.unpack_from(buf, at)
    at += _CHUNK_HEAD.size
    (clen,) = struct.unpack_from("<I", buf, at)
    compression = bytes(buf[at + 4 : at + 4 + clen]).decode()
    at += 4 + clen
    (dlen,) = struct.unpack_from("<Q", buf, at)
    at += 8
    if at + dlen > pos + 9 + length:
        raise ValueError("chunk data overruns its record")
    return ChunkRef(pos, 9 + length, start, end, usize, crc, compression, at, dlen)


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (0x{opcode:02x})"


class _ChunkDecoder:
    def __init__(self, tick_channel: int | None, events_channel: int | None, fields: Fields) -> None:
        self.fields = fields
        self.msg_size = message_size(fields)
        self.tick_channel = tick_channel
        self.events_channel = events_channel
        self._zstd = zstandard.ZstdDecompressor()

    def decompress(self, raw: bytes, ref: ChunkRef, validate_crc: bool) -> bytes:
        try:
            if ref.compression == "zstd":
                data = self._zstd.decompress(raw, max_output_size=ref.uncompressed_size)
            elif ref.compression == "":
                data = raw
            elif ref.compression == "lz4":
                import lz4.frame  # type: ignore[import-untyped]  # an mcap dependency; only other writers use it

                data = lz4.frame.decompress(raw)
            else:
                raise LogError(f"chunk at byte {ref.offset}: unsupported compression {ref.compression!r}")
        except zstandard.ZstdError as err:
            raise LogError(f"chunk at byte {ref.offset} does not decompress: {err}") from err
        if len(data) != ref.uncompressed_size:
            raise LogError(f"chunk at byte {ref.offset}: {len(data)} bytes, expected {ref.uncompressed_size}")
        if validate_crc and ref.uncompressed_crc and zlib.crc32(data) != ref.uncompressed_crc:
            raise LogError(f"chunk at byte {ref.offset} fails its CRC check: the file is damaged")
        return data

    def messages(self, data: bytes, sink: _TickSink) -> list[LogEvent]:
        """Decode one chunk's records: ticks into ``sink`` (in file order), events returned."""
        events: list[LogEvent] = []
        generic: list[bytes] = []
        pos = 0
        n = len(data)
        fields, msg_size = self.fields, self.msg_size
        rec_size = 9 + _MSG_FIXED.size + msg_size
        fixed_len = _MSG_FIXED.size + msg_size

        def close_generic() -> None:
            if generic:
                sink.put(decode_generic(generic, fields))
                generic.clear()

        while pos < n:
            opcode, length = _REC_HEAD.unpack_from(data, pos)
            if opcode == Opcode.MESSAGE:
                chan = struct.unpack_from("<H", data, pos + 9)[0]
                if chan == self.tick_channel:
                    if length == fixed_len:
                        close_generic()
                        # how many fixed-layout tick records follow back to back (one numpy pass)
                        m = (n - pos) // rec_size
                        heads = np.ndarray(
                            (m,), dtype=_HEAD_DTYPE, buffer=data, offset=pos, strides=(rec_size,)
                        )
                        ok = (heads["op"] == Opcode.MESSAGE) & (heads["len"] == fixed_len)
                        ok &= heads["chan"] == chan
                        k = m if bool(ok.all()) else int(np.argmin(ok))
                        first = pos + 9 + _MSG_FIXED.size
                        wire = np.ndarray(
                            (k, msg_size),
                            dtype=np.uint8,
                            buffer=data,
                            offset=first,
                            strides=(rec_size, 1),
                        )
                        if decode_fixed(wire, fields, out=sink.take(k)) is None:
                            sink.untake(k)
                            msgs = [
                                data[o : o + msg_size] for o in range(first, first + k * rec_size, rec_size)
                            ]
                            sink.put(decode_generic(msgs, fields))
                        pos += k * rec_size
                        continue
                    generic.append(data[pos + 9 + _MSG_FIXED.size : pos + 9 + length])
                elif chan == self.events_channel:
                    close_generic()
                    events.append(_event(data[pos + 9 + _MSG_FIXED.size : pos + 9 + length]))
            pos += 9 + length
        close_generic()
        return events


class _TickSink:
    """A growing tick array the chunks decode straight into (no per-chunk arrays to concatenate)."""

    def __init__(self, capacity: int, dtype: np.dtype) -> None:
        self.dtype = dtype
        self._buf = np.empty(max(16, capacity), dtype=dtype)
        self.n = 0

    def take(self, k: int) -> np.ndarray:
        if self.n + k > len(self._buf):
            grown = np.empty(max(2 * len(self._buf), self.n + k), dtype=self.dtype)
            grown[: self.n] = self._buf[: self.n]
            self._buf = grown
        out = self._buf[self.n : self.n + k]
        self.n += k
        return out

    def untake(self, k: int) -> None:
        self.n -= k

    def put(self, block: np.ndarray) -> None:
        self.take(len(block))[:] = block

    def result(self) -> np.ndarray:
        return self._buf[: self.n].copy() if self.n < len(self._buf) // 2 else self._buf[: self.n]


def _event(raw: bytes) -> LogEvent:
    try:
        obj = json.loads(raw)
        return LogEvent(
            kind=str(obj.get("kind", "")),
            payload=dict(obj.get("payload") or {}),
            tick=int(obj.get("tick", 0)),
            t_ns=int(obj.get("t_ns", 0)),
            wall_ns=int(obj.get("wall_ns", 0)),
        )
    except (ValueError, TypeError, AttributeError):
        return LogEvent("corrupt_event", {"raw": raw.decode(errors="replace")}, 0, 0, 0)


@dataclass
class DecodedLog:
    ticks: np.ndarray
    events: list[LogEvent]
    chunks_ok: int
    chunks_bad: list[str]


def decode_scan(scan: LogScan, *, validate_crc: bool = True, strict: bool = True) -> DecodedLog:
    """Decode every chunk a scan found. ``strict=False`` skips damaged chunks (for recovery)."""
    fields = scan.tick_fields
    dec = _ChunkDecoder(scan.channel_id(TICK_TOPIC), scan.channel_id(EVENTS_TOPIC), fields)
    rec_size = 9 + _MSG_FIXED.size + dec.msg_size
    expected = sum(ref.uncompressed_size for ref in scan.chunks) // rec_size + 1
    sink = _TickSink(expected, np.dtype(list(fields)))
    events: list[LogEvent] = []
    bad: list[str] = []
    ok = 0
    with _open(scan.path, scan.root) as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        info = os.fstat(f.fileno())
        if scan.ident != (0, 0) and (info.st_dev, info.st_ino) != scan.ident:
            raise LogError(f"{scan.path}: the file was replaced after it was scanned")
        for ref in scan.chunks:
            mark = sink.n
            try:
                data = dec.decompress(
                    mm[ref.data_offset : ref.data_offset + ref.data_length], ref, validate_crc
                )
                e = dec.messages(data, sink)
            except (LogError, struct.error, ValueError) as err:
                if strict:
                    raise LogError(f"{scan.path}: {err}") from err
                sink.n = mark  # drop whatever the damaged chunk had decoded
                bad.append(str(err))
                continue
            ok += 1
            events.extend(e)
    for chan, _, data in scan.loose_messages:
        if chan == dec.tick_channel:
            sink.put(decode_generic([data], fields))
        elif chan == dec.events_channel:
            events.append(_event(data))
    ticks = sink.result()
    return DecodedLog(ticks, events, ok, bad)


class RunLog:
    """One run's log, read back: ticks, events, metadata, config, summary."""

    def __init__(self, scan: LogScan) -> None:
        self._scan = scan
        self.path = scan.path
        #: MCAP metadata records by name (``labd``, ``config``, ``params``, ``summary``)
        self.metadata: dict[str, dict[str, str]] = {}
        for name, data in scan.metadata:
            self.metadata[name] = data  # a later record of the same name wins (the summary)

    @property
    def scan(self) -> LogScan:
        return self._scan

    @property
    def version(self) -> str:
        """The labd version that wrote the log."""
        return self.metadata.get("labd", {}).get("labd_version", "unknown")

    @property
    def run_metadata(self) -> dict[str, str]:
        return dict(self.metadata.get("labd", {}))

    @cached_property
    def config(self) -> dict[str, Any]:
        """The full resolved config the run used (as plain data)."""
        return _json_section(self.metadata, "config")

    @cached_property
    def params(self) -> dict[str, Any] | None:
        """The parameter set the run used, if one was logged."""
        return _json_section(self.metadata, "params") if "params" in self.metadata else None

    @cached_property
    def summary(self) -> dict[str, Any]:
        """The run summary written when the run ended ({} if the run never ended)."""
        return _json_section(self.metadata, "summary") if "summary" in self.metadata else {}

    @property
    def complete(self) -> bool:
        """False for a truncated log opened with ``allow_truncated=True``."""
        return self._scan.complete

    @property
    def rig(self) -> str:
        """The rig model that wrote the log; logs from before rig models are the lab cart's or, with a
        force-input plant, the Chapter 3 cart's."""
        name = self.metadata.get("labd", {}).get("rig")
        if name:
            return name
        plant = self.config.get("rig", {}).get("plant", {}) if self.config else {}
        return "ideal-cart" if plant.get("input") == "force" else "lab-cart"

    @cached_property
    def _renames(self) -> dict[str, str]:
        """Field names of a log from before rig models whose meaning now has another name: the Chapter 3
        cart logged its newtons as ``volts_*``; its rig calls them ``force_n_*``."""
        if self.metadata.get("labd", {}).get("rig") or self.rig != "ideal-cart":
            return {}
        fields = self._scan.tick_fields
        return {n: "force_n_" + n.removeprefix("volts_") for n, _ in fields if n.startswith("volts_")}

    @cached_property
    def schema(self) -> TickSchema:
        """The tick layout the log was written with (from its own /tick schema record)."""
        fields = [(self._renames.get(n, n), k) for n, k in self._scan.tick_fields]
        try:
            return schema_from_fields(fields, rig=self.rig)
        except ValueError as err:
            raise LogError(f"{self.path}: {err}") from err

    @cached_property
    def _decoded(self) -> DecodedLog:
        return decode_scan(self._scan, strict=self._scan.complete)

    def ticks(self) -> np.ndarray:
        """Every logged tick, as one array of the log's own schema, in tick order."""
        ticks = self._decoded.ticks
        names = ticks.dtype.names
        if self._renames and names is not None:
            ticks = ticks.view()
            ticks.dtype.names = tuple(self._renames.get(n, n) for n in names)
        return ticks

    def events(self) -> list[LogEvent]:
        return list(self._decoded.events)

    @property
    def channels(self) -> dict[str, Channel]:
        return {c.topic: c for c in self._scan.channels.values()}

    def attachment(self, name: str) -> bytes | None:
        return next((bytes(a.data) for a in self._scan.attachments if a.name == name), None)

    @property
    def rate_hz(self) -> float:
        """The loop rate: from the run metadata, else from the config, else from the tick times."""
        md = self.metadata.get("labd", {})
        for key in ("rate_hz",):
            if key in md:
                try:
                    return float(md[key])
                except ValueError:
                    pass
        rate = self.config.get("loop", {}).get("rate_hz") if self.config else None
        if rate:
            return float(rate)
        t = self.ticks()["t_ns"]
        return float(1e9 / np.median(np.diff(t))) if len(t) > 1 else 0.0

    def __repr__(self) -> str:
        return f"RunLog({str(self.path)!r})"


def _json_section(metadata: dict[str, dict[str, str]], name: str) -> dict[str, Any]:
    section = metadata.get(name)
    if section is None:
        return {}
    if "json" in section:
        try:
            value = json.loads(section["json"])
        except ValueError as err:
            raise LogError(f"the {name!r} metadata of the log is not valid JSON: {err}") from err
        return value if isinstance(value, dict) else {}
    return dict(section)


def open_log(path: str | Path, *, allow_truncated: bool = False, root: str | Path | None = None) -> RunLog:
    """Open a labd run log for reading.

    Raises :class:`LogError` when the file is missing, not an MCAP file, not a labd log, or truncated
    (then the message says to run ``labd logs recover``). ``allow_truncated=True`` opens a truncated
    labd log as it is — its complete chunks, damaged ones skipped — with :attr:`RunLog.complete` False.
    ``root``: the folder the log must be inside, with no link followed below it (see :func:`scan_file`).
    """
    scan = scan_file(path, root=root)
    if not scan.complete and allow_truncated and scan.is_labd:
        return RunLog(scan)
    if not scan.complete:
        if scan.is_labd:
            raise LogError(
                f"{scan.path} is truncated: {scan.problem} — its writer did not finish (killed, or the disk "
                f"filled). `labd logs recover {scan.path}` rebuilds a readable log from its "
                f"{len(scan.chunks)} complete chunk(s)"
            )
        raise LogError(
            f"{scan.path} is not a readable labd log: {scan.problem}; if it is a labd log whose writer "
            f"was killed, try `labd logs recover {scan.path}`"
        )
    if not scan.is_labd:
        topics = ", ".join(sorted(c.topic for c in scan.channels.values())) or "no channels"
        raise LogError(
            f"{scan.path} is an MCAP file but not a labd log (no labd.Tick /tick channel; it has {topics})"
        )
    return RunLog(scan)


__all__ = ["DecodedLog", "LogEvent", "LogScan", "RunLog", "decode_scan", "open_log", "scan_file"]
