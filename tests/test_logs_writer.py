"""The MCAP writer process: every tick reaches a file that independent readers decode; failures stay readable.

The files are read back with the reference ``mcap`` reader, decoded with ``mcap-protobuf-support``
(which builds its message classes from the logged FileDescriptorSet, so it knows nothing of labd), and
with labd's own bulk reader.
"""

from __future__ import annotations

import io
import json
import os
import resource
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from cart_schema import CART_SCHEMA, TICK_DTYPE, TICK_FIELD_NAMES, TICK_FIELDS
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap_protobuf.decoder import DecoderFactory

from labd.cli import main as labd_main
from labd.core.errors import ConfigError, LogError
from logs.reader import open_log
from logs.ring import TickRing
from logs.writer import (
    EST_BYTES_PER_TICK,
    MIN_FREE_BYTES,
    check_log_path,
    discard_spawned,
    spawn_writer,
    start_writer_process,
)

CONFIG = {"name": "test", "log": {"chunk_size_bytes": 65536}, "loop": {"rate_hz": 1000.0}}
PARAMS = {"name": "lab-2026", "a4_n_per_v": 12.5, "provenance": {"fit": "step series 3"}}


def _records(n: int, seed: int = 1) -> np.ndarray:
    """Records with every field distinct: large ints, negative values, tiny and huge floats, a NaN."""
    rng = np.random.default_rng(seed)
    r = np.zeros(n, dtype=TICK_DTYPE)
    r["t_ns"] = np.arange(n, dtype=np.int64) * 1_000_000  # 1 kHz
    r["seq"] = np.arange(n)
    for name, kind in TICK_FIELDS[2:]:
        if kind == "i8":
            r[name] = rng.integers(-(2**62), 2**62, n)
        else:
            r[name] = rng.normal(size=n) * 10.0 ** rng.integers(-300, 300, n)
    r["volts_law"][n // 2] = np.nan
    return r


def _push_all(ring: TickRing, recs: np.ndarray) -> None:
    for row in recs.tolist():
        while ring.backlog >= ring.capacity - 1:
            time.sleep(0.001)
        ring.push(row)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-for-bit equality of two TICK_DTYPE arrays (NaN included)."""
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_a_writer_spawned_before_its_run_writes_it_and_one_never_told_exits(tmp_path: Path) -> None:
    """A fast run boots its writer while it builds the run: the booted process takes the run as a fresh
    one would (every tick read back by the reference reader), and one the run never reaches is reaped."""
    path = tmp_path / "run.mcap"
    recs = _records(200)
    ring = TickRing.create(1024, CART_SCHEMA)
    spawned = spawn_writer()
    try:
        writer = start_writer_process(path, ring, metadata={"run_id": "r-2"}, config=CONFIG, spawned=spawned)
        assert writer.pid == spawned.pid
        _push_all(ring, recs)
        result = writer.finish({"status": "done", "ticks": 200})
    finally:
        ring.close()
        ring.unlink()
    assert result.ticks_logged == 200 and result.status == "ok"
    with open(path, "rb") as f:
        ticks = list(make_reader(f).iter_messages(topics=["/tick"]))
    assert len(ticks) == 200
    unused = spawn_writer()
    discard_spawned(unused)
    assert unused.returncode is not None  # exited, and reaped: no child left behind


def test_round_trip_through_the_reference_mcap_reader_and_protobuf_decoder(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    recs = _records(3000)
    ring = TickRing.create(1024, CART_SCHEMA)
    try:
        writer = start_writer_process(
            path, ring, metadata={"run_id": "r-1", "rate_hz": 1000.0}, config=CONFIG, params=PARAMS
        )
        ring.push_event("run_start", {"rate_hz": 1000.0})
        _push_all(ring, recs[:1500])
        ring.push_event("fault", {"code": 7})
        _push_all(ring, recs[1500:])
        ring.push_event("run_stop", {"status": "done"})
        result = writer.finish({"status": "done", "ticks": 3000})
    finally:
        ring.close()
        ring.unlink()
    assert result.ticks_logged == 3000 and result.status == "ok" and result.events_logged == 3

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.channel_message_counts[1] == 3000
        tick_ch = next(c for c in summary.channels.values() if c.topic == "/tick")
        schema = summary.schemas[tick_ch.schema_id]
        assert (tick_ch.message_encoding, schema.encoding, schema.name) == (
            "protobuf",
            "protobuf",
            "labd.Tick",
        )
        # zstd chunks, none above the configured chunk size
        assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert max(c.uncompressed_size for c in summary.chunk_indexes) <= 65536
        decoded = [(msg.log_time, m) for _, _, msg, m in reader.iter_decoded_messages(topics=["/tick"])]
        assert len(decoded) == 3000
        for k in (0, 1, 1499, 1500, 2999):
            _log_time, m = decoded[k]
            for name in TICK_FIELD_NAMES:
                want = recs[name][k]
                got = getattr(m, name)
                assert got == want or (np.isnan(want) and np.isnan(got)), (k, name)
        assert [d[0] for d in decoded] == sorted(d[0] for d in decoded)
        events = [json.loads(msg.data) for _, ch, msg in reader.iter_messages(topics=["/events"])]
        assert [e["kind"] for e in events] == ["run_start", "fault", "run_stop"]
        assert events[1]["tick"] == 1500 and events[1]["t_ns"] == recs["t_ns"][1499]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["config"]["json"]) == CONFIG
        assert json.loads(meta["params"]["json"]) == PARAMS
        assert meta["labd"]["run_id"] == "r-1" and meta["labd"]["labd_version"]
        assert json.loads(meta["summary"]["ticks_logged"]) == 3000
        attachments = {a.name: json.loads(a.data) for a in reader.iter_attachments()}
        assert attachments == {"config.json": CONFIG, "params.json": PARAMS}
    # every record's CRC checks out in a sequential pass too
    with open(path, "rb") as f:
        assert sum(1 for _ in StreamReader(f, validate_crcs=True).records) > 3000
    _check_message_indexes(path, expected=3003)

    log = open_log(path)
    assert _same(log.ticks(), recs)
    assert [e.kind for e in log.events()] == ["run_start", "fault", "run_stop"]
    assert log.config == CONFIG and log.params == PARAMS
    assert log.summary["ticks_logged"] == 3000 and log.summary["status"] == "done"


def _check_message_indexes(path: Path, expected: int) -> None:
    """Every MessageIndex entry (what seeking readers such as Foxglove use) points at its message."""
    import zstandard
    from mcap.records import Chunk, Message, MessageIndex

    seen = 0
    data = b""
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                data = zstandard.decompress(rec.data, rec.uncompressed_size)
            elif isinstance(rec, MessageIndex):
                for log_time, offset in rec.records:
                    opcode, length = data[offset], int.from_bytes(data[offset + 1 : offset + 9], "little")
                    assert opcode == 0x05
                    msg = Message.read(_stream(data[offset + 9 : offset + 9 + length]), length)
                    assert (msg.channel_id, msg.log_time) == (rec.channel_id, log_time)
                    seen += 1
    assert seen == expected


def _stream(raw: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(raw))


def test_an_unwritable_path_is_refused_before_any_process_starts(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    with pytest.raises(LogError, match="cannot create the log directory"):
        check_log_path(blocker / "run.mcap")
    with pytest.raises(LogError, match="is a directory"):
        check_log_path(tmp_path)
    with pytest.raises(ConfigError, match="more than the log disk holds"):  # the request's fault
        check_log_path(tmp_path / "huge.mcap", expected_ticks=10**15)
    ring = TickRing.create(64, CART_SCHEMA)
    try:
        with pytest.raises(LogError):
            start_writer_process(blocker / "run.mcap", ring, metadata={}, config=CONFIG)
    finally:
        ring.close()
        ring.unlink()


_PRODUCER = textwrap.dedent(
    """
    import json, sys, time
    from logs.ring import TickRing
    from logs.writer import start_writer_process
    from labd.assembly import schema_for
    from labd.config import load_config
    CART_SCHEMA = schema_for(load_config())
    TICK_FIELDS = CART_SCHEMA.fields
    path, rate = sys.argv[1], float(sys.argv[2])
    ring = TickRing.create(8192, CART_SCHEMA)
    w = start_writer_process(path, ring, metadata={"run_id": "doomed"}, config={"log": {}})
    print(json.dumps({"writer": w.pid, "ring": ring.name}), flush=True)
    ring.push_event("run_start", {})
    row = [0 if t == "i8" else 0.0 for _, t in TICK_FIELDS]
    period = 1.0 / rate
    t0 = time.monotonic()
    k = 0
    while True:
        deadline = t0 + k * period
        while time.monotonic() < deadline:
            time.sleep(0.0002)
        row[0] = int(k * period * 1e9)
        row[1] = k
        row[5] = k * 1e-3
        ring.push(row)
        k += 1
        if k % 100 == 0:
            print(json.dumps({"pushed": k, "t_ns": row[0]}), flush=True)
    """
)


def _wait_gone(pid: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while Path(f"/proc/{pid}").exists():
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat[stat.rindex(")") + 2] == "Z":
            return
        assert time.monotonic() < deadline, f"process {pid} still running"
        time.sleep(0.02)


def test_kill_9_of_the_producer_still_leaves_a_readable_log_of_everything_handed_off(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    rate = 2000.0
    proc = subprocess.Popen([sys.executable, "-c", _PRODUCER, str(path), str(rate)], stdout=subprocess.PIPE)
    assert proc.stdout is not None
    try:
        hello = json.loads(proc.stdout.readline())
        writer_pid = hello["writer"]
        last = {"pushed": 0, "t_ns": 0}
        while last["pushed"] < 2400:  # 1.2 s of ticks
            last = json.loads(proc.stdout.readline())
    finally:  # the kill is the test; it also ends a producer that went wrong
        proc.kill()
        proc.wait()
        proc.stdout.close()
    _wait_gone(writer_pid, 30.0)
    with pytest.raises(LogError, match="does not exist"):
        TickRing.attach(hello["ring"])  # the writer removed the ring: nobody else was left to
    log = open_log(path)  # complete: the writer finished the file on its own
    ticks = log.ticks()
    assert log.summary["status"] == "producer_died"
    assert len(ticks) >= last["pushed"]
    np.testing.assert_array_equal(ticks["seq"], np.arange(len(ticks)))
    # "all but at most the last 0.2 s": here everything the dead process handed off is present
    assert ticks["t_ns"][-1] >= last["t_ns"] - 0.2e9
    assert log.summary["ticks_logged"] == len(ticks) == log.summary["ticks"]
    assert [e.kind for e in log.events()] == ["run_start"]


_ATTACHED_PRODUCER = textwrap.dedent(
    """
    import sys, time
    from logs.ring import TickRing
    ring = TickRing.attach(sys.argv[1])
    TICK_FIELDS = ring.schema.fields  # the ring carries its schema
    row = [0 if t == "i8" else 0.0 for _, t in TICK_FIELDS]
    k = 0
    while True:
        row[0], row[1] = k * 1_000_000, k
        ring.push(row)
        k += 1
        if k % 500 == 0:
            print(k, flush=True)
            time.sleep(0.05)
    """
)


def test_when_the_loop_dies_under_a_live_run_manager_its_summary_is_the_one_written(tmp_path: Path) -> None:
    path = tmp_path / "loop-died.mcap"
    ring = TickRing.create(8192, CART_SCHEMA)
    try:
        writer = start_writer_process(path, ring, metadata={}, config=CONFIG)
        proc = subprocess.Popen([sys.executable, "-c", _ATTACHED_PRODUCER, ring.name], stdout=subprocess.PIPE)
        assert proc.stdout is not None
        try:
            while int(proc.stdout.readline()) < 2000:
                pass
        finally:
            proc.kill()
            proc.wait()
            proc.stdout.close()
        pushed = ring.produced
        time.sleep(0.3)  # the run manager notices the death a little later than the writer does
        result = writer.finish({"status": "failed", "stop_reason": "the loop process died"})
    finally:
        ring.close()
        ring.unlink()
    assert result.status == "producer_died" and result.ticks_logged == pushed
    log = open_log(path)
    assert log.summary["status"] == "failed" and log.summary["log_status"] == "producer_died"
    np.testing.assert_array_equal(log.ticks()["seq"], np.arange(pushed))


def test_a_killed_writer_leaves_complete_chunks_that_logs_recover_rebuilds(tmp_path: Path, capsys) -> None:
    path = tmp_path / "writer-killed.mcap"
    recs = _records(6000, seed=2)
    ring = TickRing.create(8192, CART_SCHEMA)
    try:
        writer = start_writer_process(path, ring, metadata={"run_id": "w"}, config=CONFIG, params=PARAMS)
        ring.push_event("run_start", {})
        _push_all(ring, recs)
        deadline = time.monotonic() + 20
        while ring.writer_ticks < 6000 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ring.writer_ticks == 6000  # all encoded; the last chunk is still open in memory
        assert ring.writer_alive() and ring.writer_pid == writer.pid
        writer.kill()
        assert not ring.writer_alive()
    finally:
        ring.close()
        ring.unlink()
    with pytest.raises(LogError, match="labd logs recover"):
        open_log(path)
    assert labd_main(["logs", "info", str(path), "--json"]) == 0  # info still shows what is there
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] is False and "recover" not in info["problem"] and info["summary"] == {}
    out = tmp_path / "fixed.mcap"
    assert labd_main(["logs", "recover", str(path), "-o", str(out)]) == 0
    said = capsys.readouterr().out
    log = open_log(out)
    ticks = log.ticks()
    assert f"recovered {len(ticks)} ticks" in said
    assert info["ticks"] == len(ticks)  # info on the damaged file counted exactly what recover kept
    # complete chunks only: a prefix of what was pushed, short of the open chunk at most
    per_chunk = 65536 // 456
    assert 6000 - 2 * per_chunk <= len(ticks) < 6000
    assert _same(ticks, recs[: len(ticks)])
    assert log.config == CONFIG and log.params == PARAMS
    assert log.summary["status"] == "recovered"
    assert [e.kind for e in log.events()] == ["run_start"]


def test_a_disk_full_during_the_run_is_reported_and_what_was_written_stays_readable(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    recs = _records(8000, seed=3)
    ring = TickRing.create(8192, CART_SCHEMA)
    try:
        writer = start_writer_process(path, ring, metadata={}, config=CONFIG)
        # the writer process may grow the file by ~300 kB more, then every write fails (EFBIG),
        # which is what a full disk looks like to it
        limit = path.stat().st_size + 300_000
        resource.prlimit(writer.pid, resource.RLIMIT_FSIZE, (limit, limit))
        _push_all(ring, recs)
        deadline = time.monotonic() + 20
        while not ring.writer_failed and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ring.writer_failed  # the flag the loop checks every tick
        assert "failed" in (writer.error or "") and "labd logs recover" in (writer.error or "")
        while ring.consumed < 8000 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ring.consumed == 8000  # the writer keeps draining: the producer never overflows
        with pytest.raises(LogError, match="errno"):
            writer.finish({"status": "fault"})
    finally:
        writer.kill()  # a no-op when it has finished
        ring.close()
        ring.unlink()
    assert path.stat().st_size <= limit
    with pytest.raises(LogError, match="labd logs recover"):
        open_log(path)
    assert labd_main(["logs", "recover", str(path)]) == 0
    fixed = open_log(tmp_path / "full.recovered.mcap")
    n = len(fixed.ticks())
    assert n > 300_000 // 456 // 2
    assert _same(fixed.ticks(), recs[:n])


def test_info_prints_channels_counts_duration_and_summary(tmp_path: Path, capsys) -> None:
    path = tmp_path / "info.mcap"
    recs = _records(500)
    ring = TickRing.create(1024, CART_SCHEMA)
    try:
        writer = start_writer_process(path, ring, metadata={"run_id": "info-1"}, config=CONFIG)
        _push_all(ring, recs)
        ring.push_event("run_stop", {"status": "done"})
        writer.finish({"status": "done", "rms_tracking_error_m": 0.00164})
    finally:
        ring.close()
        ring.unlink()
    assert labd_main(["logs", "info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["channels"]["/tick"] == {"encoding": "protobuf", "schema": "labd.Tick", "messages": 500}
    assert info["channels"]["/events"]["messages"] == 1
    assert info["duration_s"] == pytest.approx(0.499)
    assert info["summary"]["rms_tracking_error_m"] == 0.00164
    assert info["run"]["run_id"] == "info-1"
    assert labd_main(["logs", "info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "/tick" in text and "500" in text and "rms_tracking_error_m" in text


def test_files_that_are_not_labd_logs_say_so(tmp_path: Path, capsys) -> None:
    from mcap.writer import Writer

    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    with pytest.raises(LogError, match="not an MCAP file"):
        open_log(text)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/imu", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(LogError, match="not a labd log"):
        open_log(other)
    assert labd_main(["logs", "info", str(other)]) == 2
    assert "not a labd log" in capsys.readouterr().err
    with pytest.raises(LogError, match="no such file"):
        open_log(tmp_path / "missing.mcap")


def test_the_writer_process_ignores_ctrl_c_and_finishes_on_sigterm(tmp_path: Path) -> None:
    path = tmp_path / "term.mcap"
    ring = TickRing.create(1024, CART_SCHEMA)
    try:
        writer = start_writer_process(path, ring, metadata={}, config=CONFIG)
        _push_all(ring, _records(300))
        os.kill(writer.pid, 2)  # SIGINT: the run manager, not the writer, decides
        time.sleep(0.1)
        assert writer.alive
        writer.terminate()
        assert writer.join(timeout=20) == 0
    finally:
        ring.close()
        ring.unlink()
    log = open_log(path)
    assert len(log.ticks()) == 300 and log.summary["status"] == "aborted"


def test_a_run_too_long_for_the_disk_is_a_bad_request_not_a_full_disk(tmp_path: Path) -> None:
    """A request whose log could never fit (a week at 20 kHz) is refused as the request's fault (422 over
    the API), naming duration_s; only a disk that is really full is the rig's problem (503)."""
    from logs.writer import check_log_path

    with pytest.raises(ConfigError, match=r"duration_s: the run.s log would need .* more than the log disk"):
        check_log_path(tmp_path / "long.mcap", expected_ticks=7 * 24 * 3600 * 20000 * 1000)
    assert check_log_path(tmp_path / "fine.mcap", expected_ticks=24000) == tmp_path / "fine.mcap"


def _finished_log(path: Path, recs: np.ndarray) -> None:
    ring = TickRing.create(8192, CART_SCHEMA)
    try:
        writer = start_writer_process(path, ring, metadata={"run_id": "c"}, config=CONFIG, params=PARAMS)
        _push_all(ring, recs)
        writer.finish({"status": "done", "ticks": len(recs)})
    finally:
        ring.close()
        ring.unlink()


def test_recover_drops_a_mid_file_chunk_whose_crc_fails_and_keeps_every_other_tick(
    tmp_path: Path, capsys
) -> None:
    import zstandard
    from mcap.records import Chunk, Message

    path = tmp_path / "bad-crc.mcap"
    recs = _records(6000, seed=4)
    _finished_log(path, recs)
    # the chunks as the reference reader sees them: the log times of their messages
    chunks: list[set[int]] = []
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                data = zstandard.decompress(rec.data, rec.uncompressed_size)
                times: set[int] = set()
                at = 0
                while at < len(data):  # the chunk's records: opcode, length, body
                    opcode, length = data[at], int.from_bytes(data[at + 1 : at + 9], "little")
                    if opcode == 0x05:
                        times.add(Message.read(_stream(data[at + 9 : at + 9 + length]), length).log_time)
                    at += 9 + length
                chunks.append(times)
    assert len(chunks) >= 5
    # the chunk in the middle: flip its CRC field (opcode, length, start, end, size, then the CRC),
    # found by its content's CRC in the raw bytes just before the records
    raw = bytearray(path.read_bytes())
    middle_times = chunks[len(chunks) // 2]
    with open(path, "rb") as f:
        target = [rec for rec in StreamReader(f, emit_chunks=True).records if isinstance(rec, Chunk)][
            len(chunks) // 2
        ]
    crc = target.uncompressed_crc.to_bytes(4, "little")
    head = target.message_start_time.to_bytes(8, "little") + target.message_end_time.to_bytes(8, "little")
    at = raw.index(head + target.uncompressed_size.to_bytes(8, "little") + crc) + 24
    raw[at : at + 4] = (target.uncompressed_crc ^ 0xFFFFFFFF).to_bytes(4, "little")
    path.write_bytes(bytes(raw))
    with open(path, "rb") as f, pytest.raises(CRCValidationError):  # the reference reader agrees
        for _ in StreamReader(f, validate_crcs=True).records:
            pass

    out = tmp_path / "fixed.mcap"
    assert labd_main(["logs", "recover", str(path), "-o", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"recovered {len(recs) - len(middle_times)} ticks" in said
    assert f"{len(chunks) - 1} complete chunk(s), 1 damaged chunk(s) dropped" in said
    with open(out, "rb") as f:
        reader = make_reader(f)
        kept = [msg.log_time for _, _, msg in reader.iter_messages(topics=["/tick"])]
    all_times = set().union(*chunks)
    assert set(kept) == all_times - middle_times  # that chunk's ticks, and only those, are gone
    ticks = open_log(out).ticks()
    lost = np.flatnonzero(np.diff(ticks["seq"]) != 1)
    assert len(lost) == 1  # one gap, the size of the chunk
    first_lost = int(ticks["seq"][lost[0]]) + 1
    keep = np.r_[0:first_lost, first_lost + len(middle_times) : len(recs)]
    assert _same(ticks, recs[keep])


def test_recover_refuses_a_file_that_is_not_a_labd_log_and_writes_nothing(tmp_path: Path, capsys) -> None:
    from mcap.writer import Writer

    other = tmp_path / "imu.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/imu", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(os.urandom(4096))
    torn = tmp_path / "torn.mcap"  # the magic, then nothing that parses
    torn.write_bytes(b"\x89MCAP0\r\n" + os.urandom(4096))
    cases = [
        (other, "not a labd log (channels: /imu)"),
        (garbage, "not a labd log: it is not an MCAP file"),
        (torn, "nothing can be recovered"),
    ]
    for source, words in cases:
        out = tmp_path / f"{source.stem}.out.mcap"
        assert labd_main(["logs", "recover", str(source), "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("labd: error: ") and words in err, err
        assert not out.exists()


def test_recover_refuses_to_write_over_its_source_by_any_name(tmp_path: Path, capsys) -> None:
    path = tmp_path / "run.mcap"
    _finished_log(path, _records(500, seed=5))
    before = path.read_bytes()
    alias = tmp_path / "alias.mcap"
    alias.symlink_to(path)
    for out in (path, tmp_path / "." / "run.mcap", alias):
        assert labd_main(["logs", "recover", str(path), "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "other than the source" in err, err
    assert path.read_bytes() == before  # untouched


def test_a_full_log_disk_is_refused_naming_the_32_mib_margin(tmp_path: Path) -> None:
    """A run whose estimated log fits in the free space but not with the margin: the message says so."""
    free = shutil.disk_usage(tmp_path).free
    ticks = (free - MIN_FREE_BYTES // 2) // EST_BYTES_PER_TICK  # 16 MiB short: robust to others' writes
    with pytest.raises(LogError) as refused:
        check_log_path(tmp_path / "big.mcap", expected_ticks=ticks)
    message = str(refused.value)
    assert "plus a 32 MiB margin" in message and f"for {ticks} ticks" in message, message
    assert not (tmp_path / "big.mcap").exists()
