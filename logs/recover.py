"""Rebuilding a log whose writer never finished (killed, or the disk filled): ``labd logs recover``.

Every complete chunk is kept (its CRC checked); the partial record at the end, and any chunk that fails
its CRC, is dropped. The run's metadata and attachments at the head of the file survive any truncation,
so the rebuilt file has the config, the parameter set and every recovered tick and event, plus a
``summary`` metadata saying it was recovered (the original summary, if the file had one, is kept).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labd.core.errors import LogError
from logs.mcapfile import TickLogFile, json_metadata
from logs.reader import LogEvent, decode_scan, scan_file
from logs.record import schema_from_fields


@dataclass(frozen=True)
class RecoverResult:
    source: Path
    out: Path
    ticks: int
    events: int
    chunks_kept: int
    chunks_dropped: int
    bytes_dropped: int  # bytes after the last complete record of the source
    was_complete: bool
    problem: str | None  # why the source was unreadable (None when it was complete)
    duration_s: float  # span of the recovered tick times


def default_recover_path(src: Path) -> Path:
    return src.with_name(src.stem + ".recovered" + (src.suffix or ".mcap"))


def recover_log(src: str | Path, out: str | Path | None = None) -> RecoverResult:
    """Rebuild ``src`` into ``out`` (default ``<name>.recovered.mcap``) from its complete chunks."""
    source = Path(src)
    scan = scan_file(source)
    if not scan.is_labd:
        if scan.channels:
            topics = ", ".join(sorted(c.topic for c in scan.channels.values()))
            raise LogError(
                f"{source} is an MCAP file but not a labd log (channels: {topics}); nothing to recover"
            )
        raise LogError(
            f"{source}: no labd channel records survive ({scan.problem}); nothing can be recovered"
        )
    target = Path(out) if out is not None else default_recover_path(source)
    if target.resolve() == source.resolve():
        raise LogError("recover writes a new file: give an output path other than the source (-o OUT)")
    decoded = decode_scan(scan, strict=False)
    ticks = decoded.ticks
    events = sorted(decoded.events, key=lambda e: e.tick)
    labd_md = next((md for name, md in scan.metadata if name == "labd"), {})
    start_unix_ns = _start_unix_ns(labd_md, scan.chunks[0].message_start_time if scan.chunks else 0, ticks)
    chunk_size = _chunk_size(scan.metadata)
    original_summary = next((md for name, md in reversed(scan.metadata) if name == "summary"), None)

    try:
        schema = schema_from_fields(scan.tick_fields, rig=labd_md.get("rig", ""))
        f = TickLogFile(target, schema, chunk_size_bytes=chunk_size, start_unix_ns=start_unix_ns)
    except OSError as err:
        raise LogError(f"cannot write {target}: {err.strerror or err}") from err
    try:
        for name, md in scan.metadata:
            if name != "summary":
                f.add_metadata(name, md)
        for a in scan.attachments:
            f.add_attachment(a.name, a.media_type, bytes(a.data))
        _write_merged(f, ticks, events)
        if original_summary is not None:
            summary = dict(original_summary)
        else:
            facts = {
                "status": "recovered",
                "log_status": "recovered",
                "recovered_from": source.name,
                "reason": scan.problem,
                "ticks_logged": len(ticks),
                "chunks_dropped": len(decoded.chunks_bad),
            }
            summary = json_metadata(facts)
        f.finish(summary)
    except OSError as err:
        f.close_unfinished()
        raise LogError(f"writing {target} failed: {err.strerror or err}") from err
    t = ticks["t_ns"]
    return RecoverResult(
        source=source,
        out=target,
        ticks=len(ticks),
        events=len(events),
        chunks_kept=decoded.chunks_ok,
        chunks_dropped=len(decoded.chunks_bad),
        bytes_dropped=scan.size - scan.end_offset,
        was_complete=scan.complete,
        problem=None if scan.complete else scan.problem,
        duration_s=float((t[-1] - t[0]) * 1e-9) if len(t) > 1 else 0.0,
    )


def _write_merged(f: TickLogFile, ticks: np.ndarray, events: list[LogEvent]) -> None:
    i = 0
    for ev in events:
        cut = max(i, min(len(ticks), ev.tick))
        if cut > i:
            f.add_ticks(ticks[i:cut])
            i = cut
        f.add_event(ev.kind, ev.payload, tick=ev.tick, t_ns=ev.t_ns, wall_ns=ev.wall_ns)
    if i < len(ticks):
        f.add_ticks(ticks[i:])


def _start_unix_ns(labd_md: dict[str, str], first_log_time: int, ticks: np.ndarray) -> int:
    try:
        return int(labd_md["run_start_unix_ns"])
    except (KeyError, ValueError):
        return max(0, first_log_time - (int(ticks["t_ns"][0]) if len(ticks) else 0))


def _chunk_size(metadata: list[tuple[str, dict[str, str]]]) -> int:
    cfg = next((md for name, md in metadata if name == "config"), {})
    try:
        return int(json.loads(cfg["json"])["log"]["chunk_size_bytes"])
    except (KeyError, ValueError, TypeError):
        return 262144
