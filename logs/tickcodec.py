"""The ``/tick`` message encoding: protobuf (proto2), one flat message of every TICK_FIELDS field.

The schema is generated from :data:`logs.record.TICK_FIELDS`, so it cannot drift from the record:
message ``labd.Tick``, field numbers 1, 2, … in record order, every field ``optional`` and fixed-width
(``double`` for floats, ``sfixed64`` for integers). Because every field is always present and
fixed-width, every encoded message has the same byte layout (tag, 8 bytes, tag, 8 bytes …), which is
what lets whole blocks of ticks be encoded and decoded as numpy structured arrays. Any protobuf
decoder (Foxglove, ``mcap-protobuf-support``, ``protoc --decode``) reads the messages as ordinary
protobuf; :func:`decode_generic` is the slow, layout-independent path for messages that another tool
wrote.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from labd.errors import LogError
from logs.record import TICK_DTYPE, TICK_FIELDS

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


def _build_file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=TICK_PROTO_FILE, package="labd", syntax="proto2")
    msg = fdp.message_type.add(name="Tick")
    for number, (name, kind) in enumerate(TICK_FIELDS, start=1):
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


#: the MCAP schema data of ``/tick``: a serialized FileDescriptorSet (schema encoding "protobuf")
TICK_SCHEMA_DATA: bytes = descriptor_pb2.FileDescriptorSet(
    file=[_build_file_descriptor()]
).SerializeToString()


def tick_proto_source() -> str:
    """The ``.proto`` text of the schema (for users who want to generate code in another language)."""
    lines = [
        'syntax = "proto2";',
        "",
        "package labd;",
        "",
        "// one loop tick; see logs/record.py",
        "message Tick {",
    ]
    for number, (name, kind) in enumerate(TICK_FIELDS, start=1):
        lines.append(f"  optional {'sfixed64' if kind == 'i8' else 'double'} {name} = {number};")
    lines.append("}")
    return "\n".join(lines) + "\n"


def _payload_layout() -> tuple[np.dtype, dict[str, bytes]]:
    """The fixed byte layout of one encoded message: a tag field and a value field per tick field."""
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    tags: dict[str, bytes] = {}
    pos = 0
    for number, (name, kind) in enumerate(TICK_FIELDS, start=1):
        tag = _tag_bytes(number)
        tags[f"_tag{number}"] = tag
        names += [f"_tag{number}", name]
        formats += [f"V{len(tag)}", "<i8" if kind == "i8" else "<f8"]
        offsets += [pos, pos + len(tag)]
        pos += len(tag) + 8
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": pos}), tags


PAYLOAD_DTYPE, _TAGS = _payload_layout()
#: bytes of one encoded /tick message
TICK_MESSAGE_SIZE: int = PAYLOAD_DTYPE.itemsize


def payload_template(n: int) -> np.ndarray:
    """``n`` encoded messages with the tags filled in, ready for the values to be assigned."""
    out = np.zeros(n, dtype=PAYLOAD_DTYPE)
    for name, tag in _TAGS.items():
        out[name] = np.frombuffer(tag, dtype=f"V{len(tag)}")[0]
    return out


def encode_ticks(records: np.ndarray) -> bytes:
    """Encode a TICK_DTYPE array as concatenated ``labd.Tick`` messages of TICK_MESSAGE_SIZE bytes."""
    out = payload_template(len(records))
    for name, _ in TICK_FIELDS:
        out[name] = records[name]
    return out.tobytes()


_EXPECTED_TAGS = payload_template(1)


def _byte_positions() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Byte offsets of the tags, their expected bytes, and the offsets of the 8 value bytes per field."""
    tag_pos: list[int] = []
    tag_bytes: list[int] = []
    value_pos: list[int] = []
    fields = PAYLOAD_DTYPE.fields
    assert fields is not None
    for number, (name, _) in enumerate(TICK_FIELDS, start=1):
        tag = _TAGS[f"_tag{number}"]
        at = fields[f"_tag{number}"][1]
        tag_pos += range(at, at + len(tag))
        tag_bytes += tag
        v = fields[name][1]
        value_pos += range(v, v + 8)
    return np.array(tag_pos), np.array(tag_bytes, dtype=np.uint8), np.array(value_pos)


_TAG_POS, _TAG_BYTES, _VALUE_POS = _byte_positions()


def decode_fixed(wire: np.ndarray, out: np.ndarray | None = None) -> np.ndarray | None:
    """Decode messages in the canonical fixed layout.

    ``wire`` is an (n, TICK_MESSAGE_SIZE) uint8 array (a strided view into a chunk is fine). The value
    bytes of the 44 fields, gathered in order, *are* a TICK_DTYPE record, so decoding is one gather.
    ``out``: a contiguous TICK_DTYPE array of ``n`` records to decode into (saves a copy).
    Returns None when any message is not in that layout (then use :func:`decode_generic`).
    """
    if wire.ndim != 2 or wire.shape[1] != TICK_MESSAGE_SIZE:
        raise ValueError(f"decode_fixed needs an (n, {TICK_MESSAGE_SIZE}) uint8 array")
    if not np.array_equal(wire[:, _TAG_POS], np.broadcast_to(_TAG_BYTES, (len(wire), len(_TAG_BYTES)))):
        return None
    if out is None:
        out = np.empty(len(wire), dtype=TICK_DTYPE)
    np.take(wire, _VALUE_POS, axis=1, out=out.view(np.uint8).reshape(len(wire), TICK_DTYPE.itemsize))
    return out


@cache
def tick_message_class() -> Any:
    """The ``labd.Tick`` protobuf class built from the schema (for the generic decode path)."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_build_file_descriptor())
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(TICK_SCHEMA_NAME))


def decode_generic(messages: list[bytes]) -> np.ndarray:
    """Decode ``labd.Tick`` messages of any valid protobuf layout (absent fields are 0)."""
    cls = tick_message_class()
    out = np.zeros(len(messages), dtype=TICK_DTYPE)
    names = [name for name, _ in TICK_FIELDS]
    rows = []
    for i, data in enumerate(messages):
        msg = cls()
        try:
            msg.ParseFromString(data)
        except Exception as err:  # protobuf raises its own DecodeError type
            raise LogError(f"/tick message {i} is not a valid labd.Tick protobuf: {err}") from err
        rows.append(tuple(getattr(msg, name) for name in names))
    if rows:
        out[:] = np.array(rows, dtype=TICK_DTYPE)
    return out
