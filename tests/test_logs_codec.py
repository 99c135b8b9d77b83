"""The /tick encoding against the official protobuf library: same bytes, any layout decodes."""

from __future__ import annotations

import numpy as np
import pytest
from cart_schema import TICK_DTYPE, TICK_FIELD_NAMES, TICK_FIELDS, TICK_MESSAGE_SIZE, TICK_SCHEMA_DATA
from google.protobuf import descriptor_pb2

from labd.core.errors import LogError
from logs.tickcodec import decode_fixed, decode_generic, encode_ticks, tick_message_class, tick_proto_source


def _records(n: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    r = np.zeros(n, dtype=TICK_DTYPE)
    for name, kind in TICK_FIELDS:
        r[name] = rng.integers(-(2**63), 2**63 - 1, n) if kind == "i8" else rng.normal(size=n) * 1e3
    r["x_m"][0] = -0.0
    r["theta_rad"][1] = np.inf
    return r


def test_the_schema_is_a_descriptor_set_with_every_tick_field_in_order() -> None:
    fds = descriptor_pb2.FileDescriptorSet.FromString(TICK_SCHEMA_DATA)
    (f,) = fds.file
    (msg,) = f.message_type
    assert (f.package, msg.name, f.syntax) == ("labd", "Tick", "proto2")
    assert tuple(fld.name for fld in msg.field) == TICK_FIELD_NAMES
    assert [fld.number for fld in msg.field] == list(range(1, len(TICK_FIELDS) + 1))
    types = {
        descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE: "f8",
        descriptor_pb2.FieldDescriptorProto.TYPE_SFIXED64: "i8",
    }
    assert [types[fld.type] for fld in msg.field] == [kind for _, kind in TICK_FIELDS]
    assert "optional sfixed64 t_ns = 1;" in tick_proto_source(TICK_FIELDS)


def test_encoding_is_byte_identical_to_the_official_protobuf_serializer() -> None:
    recs = _records(50)
    data = encode_ticks(recs)
    assert len(data) == 50 * TICK_MESSAGE_SIZE
    cls = tick_message_class(TICK_FIELDS)
    for k in range(50):
        msg = cls(**{name: recs[name][k].item() for name in TICK_FIELD_NAMES})
        assert msg.SerializeToString() == data[k * TICK_MESSAGE_SIZE : (k + 1) * TICK_MESSAGE_SIZE]
        parsed = cls.FromString(data[k * TICK_MESSAGE_SIZE : (k + 1) * TICK_MESSAGE_SIZE])
        assert [getattr(parsed, n) for n in TICK_FIELD_NAMES] == [recs[n][k].item() for n in TICK_FIELD_NAMES]


def test_fixed_decode_round_trips_bit_for_bit() -> None:
    recs = _records(200)
    wire = np.frombuffer(encode_ticks(recs), dtype=np.uint8).reshape(200, TICK_MESSAGE_SIZE)
    out = decode_fixed(wire, TICK_FIELDS)
    assert out is not None and out.tobytes() == recs.tobytes()


def test_messages_in_another_layout_decode_through_the_generic_path() -> None:
    cls = tick_message_class(TICK_FIELDS)
    sparse = cls(t_ns=123, volts_applied=-1.5).SerializeToString()  # absent fields are 0
    assert len(sparse) != TICK_MESSAGE_SIZE
    wire = np.frombuffer(sparse.ljust(TICK_MESSAGE_SIZE, b"\0"), dtype=np.uint8).reshape(1, -1)
    assert decode_fixed(wire, TICK_FIELDS) is None  # not the canonical layout: refused, not misread
    out = decode_generic([sparse], TICK_FIELDS)
    assert out["t_ns"][0] == 123 and out["volts_applied"][0] == -1.5 and out["x_m"][0] == 0.0
    with pytest.raises(LogError, match=r"not a valid labd\.Tick"):
        decode_generic([b"\xff\xff\xff"], TICK_FIELDS)


def test_a_log_written_by_another_tool_with_the_reference_writer_reads_back(tmp_path) -> None:
    """Messages the official serializer wrote, full and sparse, through the reference MCAP writer."""
    from mcap.writer import Writer

    from logs.reader import open_log

    cls = tick_message_class(TICK_FIELDS)
    recs = _records(30)
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=2048)
        w.start()
        sid = w.register_schema("labd.Tick", "protobuf", TICK_SCHEMA_DATA)
        cid = w.register_channel("/tick", "protobuf", sid)
        for k in range(30):
            if k % 3 == 0:  # sparse: only some fields present (the rest must read as 0)
                msg = cls(t_ns=int(recs["t_ns"][k]), x_m=float(recs["x_m"][k]))
            else:
                msg = cls(**{name: recs[name][k].item() for name in TICK_FIELD_NAMES})
            w.add_message(cid, k, msg.SerializeToString(), k)
        w.finish()
    ticks = open_log(path).ticks()
    assert len(ticks) == 30
    for k in range(30):
        if k % 3 == 0:
            assert ticks["t_ns"][k] == recs["t_ns"][k] and ticks["x_m"][k] == recs["x_m"][k]
            assert ticks["volts_applied"][k] == 0.0 and ticks["seq"][k] == 0
        else:
            assert ticks[k].tobytes() == recs[k].tobytes()
