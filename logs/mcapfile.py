"""A chunked MCAP file writer specialised for tick logs: whole blocks of ticks become chunk bytes at once.

The generic ``mcap.writer.Writer`` builds every message record in Python (≈10 µs each). Here a block
of ticks is laid out as a numpy structured array that *is* the chunk's byte stream — MCAP message
record header (opcode, length, channel, sequence, log time, publish time) followed by the fixed-layout
protobuf payload (:mod:`logs.tickcodec`) — so encoding costs a few field copies per block. Everything
else (schemas, channels, metadata, attachments, chunk and message indexes, statistics, summary offsets,
footer) is written with ``mcap.records`` exactly as the reference writer does, and the tests read the
files back with the reference reader.

File layout: magic, header, schemas, channels, metadata (``labd``, ``config``, ``params``), attachments
(config and parameter set as JSON), then zstd chunks each followed by its message indexes, the
``summary`` metadata, data end, summary section, footer, magic. Each chunk is flushed to the OS as soon
as it is complete, so a writer killed mid-run leaves every complete chunk on disk for
``labd logs recover``.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import time
import zlib
from collections import defaultdict
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from labd.core import __version__
from logs.record import TickSchema
from logs.tickcodec import TICK_SCHEMA_NAME, Fields, payload_layout, schema_data

MCAP_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
TICK_TOPIC = "/tick"
EVENTS_TOPIC = "/events"
EVENT_SCHEMA_NAME = "labd.Event"
#: the JSON Schema of /events messages
EVENT_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": EVENT_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "kind": {"type": "string", "description": "run_start, run_stop, fault, estop, overrun, …"},
        "tick": {"type": "integer", "description": "ticks logged before the event"},
        "t_ns": {"type": "integer", "description": "t_ns of the last tick before the event"},
        "wall_ns": {"type": "integer", "description": "host wall-clock time, ns since the Unix epoch"},
        "payload": {"type": "object"},
    },
    "required": ["kind", "tick", "t_ns", "payload"],
}
PROFILE = ""  # not a ROS profile
LIBRARY = f"labd {__version__}"

_MSG_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MSG_HEADER_SIZE = _MSG_HEADER.size  # 31


@cache
def record_dtype(tick_fields: Fields) -> np.dtype:
    """One MCAP message record holding one /tick message: the bytes of a chunk's tick stretch."""
    payload, _ = payload_layout(tick_fields)
    names = ["_op", "_len", "_chan", "_seq", "_log_time", "_pub_time"]
    formats: list[Any] = ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"]
    offsets = [0, 1, 9, 11, 15, 23]
    fields = payload.fields
    assert fields is not None
    for name in payload.names or ():
        sub, off = fields[name][0], fields[name][1]
        names.append(name)
        formats.append(sub)
        offsets.append(_MSG_HEADER_SIZE + off)
    return np.dtype(
        {
            "names": names,
            "formats": formats,
            "offsets": offsets,
            "itemsize": _MSG_HEADER_SIZE + payload.itemsize,
        }
    )


@dataclass(frozen=True)
class FileStats:
    ticks: int
    events: int
    chunks: int
    bytes: int


class TickLogFile:
    """Writes one run's MCAP file. Not thread-safe; used by the writer process only."""

    def __init__(
        self,
        path: str | Path,
        schema: TickSchema,
        *,
        chunk_size_bytes: int = 262144,
        start_unix_ns: int | None = None,
        zstd_level: int = 1,  # measured on sim logs: same ratio as level 3-9 (float noise), 2-6x faster
    ) -> None:
        self.path = Path(path)
        self.schema = schema
        self._record_dtype = record_dtype(schema.fields)
        self._record_size = int(self._record_dtype.itemsize)
        self.chunk_size_bytes = int(chunk_size_bytes)
        if self.chunk_size_bytes < 2 * self._record_size:
            raise ValueError(f"chunk_size_bytes {chunk_size_bytes} is too small for a tick record")
        self.start_unix_ns = time.time_ns() if start_unix_ns is None else int(start_unix_ns)
        self._f: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in finish()/close()
        self._pos = 0
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: dict[int, int] = defaultdict(int)
        self._message_start = 0
        self._message_end = 0
        self._messages = 0
        # the chunk being built
        self._pieces: list[bytes] = []
        self._chunk_bytes = 0
        self._chunk_ticks: list[tuple[int, np.ndarray]] = []  # (offset of first record, log times)
        self._chunk_events: list[tuple[int, int]] = []  # (log time, offset)
        self._chunk_start = 0
        self._chunk_end = 0
        self._chunk_opened_s = 0.0
        self._template = _record_template(schema.fields, max(1, self.chunk_size_bytes // self._record_size))
        self.ticks_written = 0
        self.events_written = 0
        self._finished = False

        self._write(MCAP_MAGIC)
        self._write_record(Header(profile=PROFILE, library=LIBRARY))
        self.tick_channel = self._add_channel(
            TICK_TOPIC, "protobuf", TICK_SCHEMA_NAME, "protobuf", schema_data(schema.fields)
        )
        self.events_channel = self._add_channel(
            EVENTS_TOPIC, "json", EVENT_SCHEMA_NAME, "jsonschema", json.dumps(EVENT_JSON_SCHEMA).encode()
        )
        assert self.tick_channel == int(self._template["_chan"][0])
        self.last_good_offset = self._pos

    # --- low-level --------------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)

    def _write_record(self, record: Any) -> int:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        offset = self._pos
        self._write(data)
        return offset

    def _add_channel(self, topic: str, msg_enc: str, schema_name: str, schema_enc: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=schema_enc, name=schema_name)
        self._schemas.append(schema)
        self._write_record(schema)
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=msg_enc,
            schema_id=schema.id,
            metadata={},
        )
        self._channels.append(channel)
        self._write_record(channel)
        return channel.id

    def sync(self) -> None:
        """Push what is written to the OS (and remember the offset of the last complete record)."""
        self._f.flush()
        self.last_good_offset = self._pos

    # --- file-level records ----------------------------------------------------------------------
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        record = Metadata(name=name, metadata={str(k): str(v) for k, v in data.items()})
        builder = RecordBuilder()
        record.write(builder)
        raw = builder.end()
        offset = self._pos
        self._write(raw)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(raw), name=name))
        self.sync()

    def add_attachment(self, name: str, media_type: str, data: bytes) -> None:
        now = time.time_ns()
        record = Attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)
        builder = RecordBuilder()
        record.write(builder)
        raw = builder.end()
        offset = self._pos
        self._write(raw)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=len(raw),
                create_time=now,
                log_time=now,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )
        self.sync()

    # --- messages -----------------------------------------------------------------------------------
    def add_ticks(self, records: np.ndarray) -> None:
        """Append a block of the schema's records; chunks are finalised whenever the next would not fit."""
        per_chunk = len(self._template)
        i = 0
        while i < len(records):
            room = (self.chunk_size_bytes - self._chunk_bytes) // self._record_size
            if room <= 0:
                self.flush_chunk()
                continue
            n = min(room, len(records) - i, per_chunk)
            self._append_ticks(records[i : i + n])
            i += n

    def _append_ticks(self, block: np.ndarray) -> None:
        n = len(block)
        out = self._template[:n]
        log_times = block["t_ns"].astype("<u8") + np.uint64(self.start_unix_ns)
        out["_seq"] = (np.arange(self.ticks_written, self.ticks_written + n) & 0xFFFFFFFF).astype("<u4")
        out["_log_time"] = log_times
        out["_pub_time"] = log_times
        for name in self.schema.names:
            out[name] = block[name]
        first = not self._pieces
        if first:
            self._chunk_opened_s = time.monotonic()
        self._chunk_ticks.append((self._chunk_bytes, log_times))
        self._pieces.append(out.tobytes())
        self._chunk_bytes += n * self._record_size
        self._note_times(int(log_times.min()), int(log_times.max()), first)
        self._counts[self.tick_channel] += n
        self.ticks_written += n

    def add_event(self, kind: str, payload: dict[str, Any], *, tick: int, t_ns: int, wall_ns: int) -> None:
        data = json.dumps(
            {"kind": kind, "tick": tick, "t_ns": t_ns, "wall_ns": wall_ns, "payload": payload}, default=str
        ).encode()
        size = _MSG_HEADER_SIZE + len(data)
        if self._chunk_bytes and self._chunk_bytes + size > self.chunk_size_bytes:
            self.flush_chunk()
        log_time = self.start_unix_ns + max(0, int(t_ns))
        first = not self._pieces
        if first:
            self._chunk_opened_s = time.monotonic()
        self._chunk_events.append((log_time, self._chunk_bytes))
        self._pieces.append(
            _MSG_HEADER.pack(
                Opcode.MESSAGE, size - 9, self.events_channel, self.events_written, log_time, log_time
            )
            + data
        )
        self._chunk_bytes += size
        self._note_times(log_time, log_time, first)
        self._counts[self.events_channel] += 1
        self.events_written += 1

    def _note_times(self, lo: int, hi: int, first: bool) -> None:
        if first:
            self._chunk_start, self._chunk_end = lo, hi
        else:
            self._chunk_start = min(self._chunk_start, lo)
            self._chunk_end = max(self._chunk_end, hi)

    @property
    def chunk_age_s(self) -> float:
        """Seconds since the open chunk got its first message (0 when it is empty)."""
        return time.monotonic() - self._chunk_opened_s if self._pieces else 0.0

    def flush_chunk(self) -> None:
        """Compress and write the open chunk and its message indexes (no-op when empty)."""
        if not self._pieces:
            return
        data = b"".join(self._pieces)
        compressed = self._zstd.compress(data)
        n_messages = sum(len(t) for _, t in self._chunk_ticks) + len(self._chunk_events)
        start, end = self._chunk_start, self._chunk_end
        compression = b"zstd"
        body_len = 8 + 8 + 8 + 4 + 4 + len(compression) + 8 + len(compressed)
        chunk_offset = self._pos
        self._write(
            struct.pack("<BQQQQI", Opcode.CHUNK, body_len, start, end, len(data), zlib.crc32(data))
            + struct.pack("<I", len(compression))
            + compression
            + struct.pack("<Q", len(compressed))
        )
        self._write(compressed)
        chunk_length = self._pos - chunk_offset
        index_offsets: dict[int, int] = {}
        index_start = self._pos
        if self._chunk_ticks:
            index_offsets[self.tick_channel] = self._pos
            self._write(_tick_message_index(self.tick_channel, self._chunk_ticks, self._record_size))
        if self._chunk_events:
            index_offsets[self.events_channel] = self._pos
            entries = b"".join(struct.pack("<QQ", t, o) for t, o in self._chunk_events)
            self._write(
                struct.pack(
                    "<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(entries), self.events_channel, len(entries)
                )
                + entries
            )
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets=index_offsets,
                message_index_length=self._pos - index_start,
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )
        if self._messages == 0:
            self._message_start, self._message_end = start, end
        else:
            self._message_start = min(self._message_start, start)
            self._message_end = max(self._message_end, end)
        self._messages += n_messages
        self._pieces.clear()
        self._chunk_ticks.clear()
        self._chunk_events.clear()
        self._chunk_bytes = 0
        self._chunk_start = self._chunk_end = 0
        self.sync()

    # --- the end ------------------------------------------------------------------------------------
    def finish(self, summary: dict[str, str] | None = None) -> FileStats:
        """Write the last chunk, the ``summary`` metadata, the summary section and the footer; close."""
        self.flush_chunk()
        if summary is not None:
            self.add_metadata("summary", summary)
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._pos
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: list[Any]) -> None:
            if not records:
                return
            begin = builder.count
            for r in records:
                r.write(builder)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode, group_start=summary_start + begin, group_length=builder.count - begin
                )
            )

        stats = Statistics(
            attachment_count=len(self._attachment_indexes),
            channel_count=len(self._channels),
            channel_message_counts=dict(self._counts),
            chunk_count=len(self._chunk_indexes),
            message_count=self._messages,
            message_end_time=self._message_end,
            message_start_time=self._message_start,
            metadata_count=len(self._metadata_indexes),
            schema_count=len(self._schemas),
        )
        group(Opcode.SCHEMA, list(self._schemas))
        group(Opcode.CHANNEL, list(self._channels))
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, list(self._chunk_indexes))
        group(Opcode.ATTACHMENT_INDEX, list(self._attachment_indexes))
        group(Opcode.METADATA_INDEX, list(self._metadata_indexes))
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary_data = builder.end()
        crc = zlib.crc32(summary_data)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc
        )
        self._write(summary_data)
        self._write_record(
            Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)
        )
        self._write(MCAP_MAGIC)
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        self._finished = True
        return FileStats(self.ticks_written, self.events_written, len(self._chunk_indexes), self._pos)

    def close_unfinished(self) -> None:
        """After a write failure: cut the file back to its last complete record and close it."""
        if self._finished:
            return
        self._finished = True
        self._pieces.clear()
        with contextlib.suppress(OSError):
            self._f.close()
        with contextlib.suppress(OSError):
            os.truncate(self.path, self.last_good_offset)

    @property
    def finished(self) -> bool:
        return self._finished


def _record_template(fields: Fields, n: int) -> np.ndarray:
    dtype = record_dtype(fields)
    out = np.zeros(n, dtype=dtype)
    out["_op"] = Opcode.MESSAGE
    out["_len"] = dtype.itemsize - 9
    out["_chan"] = 1
    for name, tag in payload_layout(fields)[1].items():
        out[name] = np.frombuffer(tag, dtype=f"V{len(tag)}")[0]
    return out


def _tick_message_index(channel_id: int, stretches: list[tuple[int, np.ndarray]], record_size: int) -> bytes:
    parts = []
    for first_offset, log_times in stretches:
        entries = np.empty((len(log_times), 2), dtype="<u8")
        entries[:, 0] = log_times
        entries[:, 1] = first_offset + np.arange(len(log_times), dtype=np.uint64) * np.uint64(record_size)
        parts.append(entries.tobytes())
    body = b"".join(parts)
    return struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(body), channel_id, len(body)) + body


def json_metadata(data: dict[str, Any]) -> dict[str, str]:
    """Flatten a nested dict into MCAP metadata (string → string): dotted keys with JSON values,
    plus the whole thing under ``"json"`` so it can be read back exactly."""
    flat: dict[str, str] = {"json": json.dumps(data, sort_keys=True, default=str)}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            flat[prefix] = node if isinstance(node, str) else json.dumps(node, default=str)

    walk("", data)
    return flat


__all__ = [
    "EVENTS_TOPIC",
    "EVENT_JSON_SCHEMA",
    "TICK_TOPIC",
    "FileStats",
    "TickLogFile",
    "json_metadata",
    "record_dtype",
]
