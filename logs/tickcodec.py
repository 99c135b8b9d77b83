"""The ``/tick`` message encoding: protobuf (proto2), one flat message of every field of a tick schema.

The protobuf schema is generated from the rig's :class:`logs.record.TickSchema`, so it cannot drift
from the record: message ``labd.Tick``, field numbers 1, 2, … in record order, every field ``optional``
and fixed-width (``double`` for floats, ``sfixed64`` for integers). Because every field is always present
and fixed-width, every encoded message has the same byte layout (tag, 8 bytes, tag, 8 bytes …), which is
what lets whole blocks of ticks be encoded and decoded as numpy structured arrays. Any protobuf decoder
(Foxglove, ``mcap-protobuf-support``, ``protoc --decode``) reads the messages as ordinary protobuf;
:func:`decode_generic` is the slow, layout-independent path for messages that another tool wrote.

Every function takes the field list (``TickSchema.fields``: hashable, so layouts are cached per rig);
:func:`fields_from_schema_data` recovers it from a log's descriptor set, so old logs decode as written.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from labd.core.errors import LogError

Fields = tuple[tuple[str, str], ...]

TICK_SCHEMA_NAME = "labd.Tick"
TICK_PROTO_FILE = "labd/tick.proto"
_WIRE_I64 = 1  # protobuf wire type "64-bit"


def _tag_bytes(field_number: int) -> bytes:
    key = (field_number << 3) | _WIRE_I64
    out = bytearray()
    while True:
        byte = key & 0x7F
        key >>= 7
        if key:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _build_file_descriptor(fields: Fields) -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=TICK_PROTO_FILE, package="labd", syntax="proto2")
    msg = fdp.message_type.add(name="Tick")
    for number, (name, kind) in enumerate(fields, start=1):
        msg.field.add(
            name=name,
            number=number,
            label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL,
            type=(
                descriptor_pb2.FieldDescriptorProto.TYPE_SFIXED64
                if kind == "i8"
                else descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE
            ),
        )
    return fdp


@cache
def schema_data(fields: Fields) -> bytes:
    """The MCAP schema data of ``/tick``: a serialized FileDescriptorSet (schema encoding "protobuf")."""
    return descriptor_pb2.FileDescriptorSet(file=[_build_file_descriptor(fields)]).SerializeToString()


def fields_from_schema_data(data: bytes) -> Fields:
    """The field list of a ``labd.Tick`` descriptor set (any labd version's log)."""
    fds = descriptor_pb2.FileDescriptorSet()
    try:
        fds.ParseFromString(data)
    except Exception as err:  # protobuf raises its own DecodeError type
        raise LogError(f"the /tick schema is not a protobuf descriptor set: {err}") from err
    for f in fds.file:
        for msg in f.message_type:
            if f"{f.package}.{msg.name}" == TICK_SCHEMA_NAME:
                sfixed = descriptor_pb2.FieldDescriptorProto.TYPE_SFIXED64
                fields = sorted(msg.field, key=lambda fd: fd.number)
                return tuple((fd.name, "i8" if fd.type == sfixed else "f8") for fd in fields)
    raise LogError(f"the /tick schema has no {TICK_SCHEMA_NAME} message")


def fields_of(records: np.ndarray) -> Fields:
    """The field list of a structured tick array (its dtype is the schema's)."""
    names = records.dtype.names or ()
    return tuple((n, "i8" if records.dtype[n].kind == "i" else "f8") for n in names)


def tick_proto_source(fields: Fields) -> str:
    """The ``.proto`` text of the schema (for users who want to generate code in another language)."""
    lines = [
        'syntax = "proto2";',
        "",
        "package labd;",
        "",
        "// one loop tick; see logs/record.py",
        "message Tick {",
    ]
    for number, (name, kind) in enumerate(fields, start=1):
        lines.append(f"  optional {'sfixed64' if kind == 'i8' else 'double'} {name} = {number};")
    lines.append("}")
    return "\n".join(lines) + "\n"


@cache
def payload_layout(fields: Fields) -> tuple[np.dtype, dict[str, bytes]]:
    """The fixed byte layout of one encoded message: a tag field and a value field per tick field."""
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    tags: dict[str, bytes] = {}
    pos = 0
    for number, (name, kind) in enumerate(fields, start=1):
        tag = _tag_bytes(number)
        tags[f"_tag{number}"] = tag
        names += [f"_tag{number}", name]
        formats += [f"V{len(tag)}", "<i8" if kind == "i8" else "<f8"]
        offsets += [pos, pos + len(tag)]
        pos += len(tag) + 8
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": pos}), tags


def message_size(fields: Fields) -> int:
    """Bytes of one encoded /tick message."""
    return int(payload_layout(fields)[0].itemsize)


def payload_template(fields: Fields, n: int) -> np.ndarray:
    """``n`` encoded messages with the tags filled in, ready for the values to be assigned."""
    dtype, tags = payload_layout(fields)
    out = np.zeros(n, dtype=dtype)
    for name, tag in tags.items():
        out[name] = np.frombuffer(tag, dtype=f"V{len(tag)}")[0]
    return out


def encode_ticks(records: np.ndarray) -> bytes:
    """Encode a tick array as concatenated ``labd.Tick`` messages of its schema's message size."""
    fields = fields_of(records)
    out = payload_template(fields, len(records))
    for name, _ in fields:
        out[name] = records[name]
    return out.tobytes()


@cache
def _byte_positions(fields: Fields) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Byte offsets of the tags, their expected bytes, and the offsets of the 8 value bytes per field."""
    tag_pos: list[int] = []
    tag_bytes: list[int] = []
    value_pos: list[int] = []
    dtype, tags = payload_layout(fields)
    layout = dtype.fields
    assert layout is not None
    for number, (name, _) in enumerate(fields, start=1):
        tag = tags[f"_tag{number}"]
        at = layout[f"_tag{number}"][1]
        tag_pos += range(at, at + len(tag))
        tag_bytes += tag
        v = layout[name][1]
        value_pos += range(v, v + 8)
    return np.array(tag_pos), np.array(tag_bytes, dtype=np.uint8), np.array(value_pos)


def decode_fixed(wire: np.ndarray, fields: Fields, out: np.ndarray | None = None) -> np.ndarray | None:
    """Decode messages in the canonical fixed layout.

    ``wire`` is an (n, message_size) uint8 array (a strided view into a chunk is fine). The value bytes
    of the fields, gathered in order, *are* a record of the schema's dtype, so decoding is one gather.
    ``out``: a contiguous array of ``n`` records of that dtype to decode into (saves a copy).
    Returns None when any message is not in that layout (then use :func:`decode_generic`).
    """
    size = message_size(fields)
    if wire.ndim != 2 or wire.shape[1] != size:
        raise ValueError(f"decode_fixed needs an (n, {size}) uint8 array")
    tag_pos, tag_bytes, value_pos = _byte_positions(fields)
    if not np.array_equal(wire[:, tag_pos], np.broadcast_to(tag_bytes, (len(wire), len(tag_bytes)))):
        return None
    dtype = np.dtype(list(fields))
    if out is None:
        out = np.empty(len(wire), dtype=dtype)
    np.take(wire, value_pos, axis=1, out=out.view(np.uint8).reshape(len(wire), dtype.itemsize))
    return out


@cache
def tick_message_class(fields: Fields) -> Any:
    """The ``labd.Tick`` protobuf class built from the schema (for the generic decode path)."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_build_file_descriptor(fields))
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(TICK_SCHEMA_NAME))


def decode_generic(messages: list[bytes], fields: Fields) -> np.ndarray:
    """Decode ``labd.Tick`` messages of any valid protobuf layout (absent fields are 0)."""
    cls = tick_message_class(fields)
    dtype = np.dtype(list(fields))
    out = np.zeros(len(messages), dtype=dtype)
    names = [name for name, _ in fields]
    rows = []
    for i, data in enumerate(messages):
        msg = cls()
        try:
            msg.ParseFromString(data)
        except Exception as err:  # protobuf raises its own DecodeError type
            raise LogError(f"/tick message {i} is not a valid labd.Tick protobuf: {err}") from err
        rows.append(tuple(getattr(msg, name) for name in names))
    if rows:
        out[:] = np.array(rows, dtype=dtype)
    return out
