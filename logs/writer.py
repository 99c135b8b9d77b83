"""The MCAP log writer: its own process, fed by a :class:`~logs.ring.TickRing`, never on the loop's thread.

``start_writer_process(path, ring_name, metadata=…, config=…, params=…)`` checks the path, starts
``python -m logs.writer`` and returns once the file is open and its header, config and parameter set
are on disk (so an unwritable path is a :class:`LogError` before the run arms). The writer then drains
the ring every few milliseconds, encodes whole blocks of ticks (:mod:`logs.mcapfile`) and writes zstd
chunks. ``WriterHandle.finish(summary)`` drains the rest, writes the summary as metadata and closes
the file.

When the producer (the loop process) dies — kill -9 included — or the process that started the
writer goes away, the writer drains everything already handed off, writes a summary with status
``producer_died`` / ``abandoned`` and finishes a readable file, then removes the ring. When a write
fails (disk full, file size limit, I/O error) the writer publishes ``WRITER_FAILED`` in the ring header
(the loop checks it every tick and faults), cuts the file back to its last complete chunk (readable
after ``labd logs recover``), keeps draining the ring so the producer never overflows, and reports the
error to :meth:`WriterHandle.finish`.

Protocol with the parent: one JSON line per message on the child's stdin (``start``, ``finish``,
``abort``) and stdout (``ready``, ``error``, ``done``).
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from labd import __version__
from labd.config import LabConfig
from labd.errors import LogError
from logs.mcapfile import TickLogFile, json_metadata
from logs.ring import WRITER_DONE, WRITER_FAILED, WRITER_RUNNING, RingEvent, TickRing

#: the writer sleeps this long when the ring is empty (the ring holds seconds of ticks)
POLL_S = 0.01
#: a chunk is written at least this often, so a killed writer loses at most this much
MAX_CHUNK_AGE_S = 0.5
#: after the producer died, how long the writer waits for the parent's summary before finishing alone
PARENT_GRACE_S = 10.0
#: refuse to start a log when less than this is free (plus the run's estimated size)
MIN_FREE_BYTES = 32 * 1024 * 1024
#: a generous estimate of the compressed bytes one tick takes on disk
EST_BYTES_PER_TICK = 320  # measured: ~250 B/tick for a sim run with zstd
_START_TIMEOUT_S = 60.0  # importing numpy & co. on a loaded 2-core machine can take seconds


@dataclass(frozen=True)
class WriterResult:
    """What the writer reports when it has finished a file."""

    path: Path
    ticks_logged: int
    events_logged: int
    chunks: int
    bytes: int
    status: str  # "ok", "producer_died", "abandoned", "aborted", "failed"
    error: str | None = None
    events_dropped: int = 0
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def ticks(self) -> int:
        """Alias of :attr:`ticks_logged`."""
        return self.ticks_logged


def check_log_path(path: str | Path, *, expected_ticks: int = 0) -> Path:
    """Check up front that a log can be written at ``path``; raise :class:`LogError` if not.

    Creates missing parent directories. ``expected_ticks`` (rate × duration) adds an estimate of the
    file's size to the free-space check.
    """
    p = Path(path)
    if p.exists() and p.is_dir():
        raise LogError(f"log path {p} is a directory, not a file")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise LogError(f"cannot create the log directory {p.parent}: {err.strerror or err}") from err
    if not os.access(p.parent, os.W_OK | os.X_OK):
        raise LogError(f"log directory {p.parent} is not writable")
    try:
        free = shutil.disk_usage(p.parent).free
    except OSError as err:
        raise LogError(f"cannot check free space for {p}: {err}") from err
    need = MIN_FREE_BYTES + max(0, expected_ticks) * EST_BYTES_PER_TICK
    if free < need:
        raise LogError(
            f"not enough disk space for the log {p}: {free / 1e6:.1f} MB free, "
            f"{need / 1e6:.1f} MB needed (the disk is full or nearly so)"
        )
    return p


def default_params(config: Mapping[str, Any]) -> dict[str, Any] | None:
    """The parameter set a run uses when none is named: the model constants of the config's rig.plant."""
    plant = (config.get("rig") or {}).get("plant")
    if not isinstance(plant, dict):
        return None
    return {"origin": "rig.plant of the run's config", **plant}


class WriterHandle:
    """The parent's handle on a running writer process."""

    def __init__(self, proc: subprocess.Popen[bytes], path: Path, ring_name: str) -> None:
        self._proc = proc
        self.path = path
        self.ring_name = ring_name
        self._buf = b""
        self._messages: list[dict[str, Any]] = []
        self._result: WriterResult | None = None
        self._error: str | None = None
        assert proc.stdout is not None
        self._out: IO[bytes] = proc.stdout
        os.set_blocking(self._out.fileno(), False)

    @property
    def pid(self) -> int:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    @property
    def error(self) -> str | None:
        """The writer's failure message, if it has reported one (non-blocking)."""
        self._read_messages(0.0)
        return self._error

    def _read_messages(self, timeout_s: float) -> None:
        fd = self._out.fileno()
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([fd], [], [], remaining)
            except (OSError, ValueError):
                return
            if not ready:
                return
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                continue
            except OSError:
                return
            if not chunk:  # EOF: the writer has exited
                return
            self._buf += chunk
            while b"\n" in self._buf:
                line, self._buf = self._buf.split(b"\n", 1)
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                self._messages.append(msg)
                if msg.get("event") == "error":
                    self._error = str(msg.get("message"))
            if timeout_s == 0.0:
                continue
            if any(m.get("event") in ("done", "ready") for m in self._messages):
                return

    def _wait_for(self, event: str, timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            for i, m in enumerate(self._messages):
                if m.get("event") == event:
                    return self._messages.pop(i)
            if m_err := next((m for m in self._messages if m.get("event") == "fatal"), None):
                raise LogError(str(m_err.get("message")))
            left = deadline - time.monotonic()
            if left <= 0:
                raise LogError(f"the log writer (pid {self.pid}) did not answer within {timeout_s:.0f} s")
            if self._proc.poll() is not None:
                self._read_messages(0.0)
                if any(m.get("event") in (event, "fatal") for m in self._messages):
                    continue
                raise LogError(
                    f"the log writer (pid {self.pid}) exited with code {self._proc.returncode} "
                    f"before '{event}'; {self.path} may need `labd logs recover`"
                )
            self._read_messages(min(left, 0.2))

    def _send(self, msg: dict[str, Any]) -> None:
        assert self._proc.stdin is not None
        try:
            self._proc.stdin.write(json.dumps(msg, default=_json_default).encode() + b"\n")
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError) as err:
            raise LogError(f"the log writer (pid {self.pid}) is gone: {err}") from err

    def finish(self, summary: dict[str, Any], timeout: float = 60.0) -> WriterResult:
        """Drain the ring, write ``summary`` as the ``summary`` metadata, close the file.

        The writer sets ``summary["ticks_logged"]`` to the number of ticks it wrote. Raises
        :class:`LogError` when the writer failed (the file is readable up to the failure, after
        ``labd logs recover``) or does not answer in time.
        """
        if self._result is not None:
            return self._result
        self._send({"cmd": "finish", "summary": summary})
        return self.collect(timeout)

    def abort(self, timeout: float = 30.0) -> WriterResult | None:
        """Stop now: write what was handed off so far, close the file with status ``aborted``."""
        if self._result is not None:
            return self._result
        try:
            self._send({"cmd": "abort"})
            return self.collect(timeout, raise_on_error=False)
        except LogError:
            self.kill()
            return None

    def collect(self, timeout: float, *, raise_on_error: bool = True) -> WriterResult:
        """Wait for the writer's final answer: after finish/abort, or when it finished by itself."""
        done = self._wait_for("done", timeout)
        self.join(timeout=10.0)
        res = WriterResult(
            path=self.path,
            ticks_logged=int(done["ticks_logged"]),
            events_logged=int(done["events_logged"]),
            chunks=int(done["chunks"]),
            bytes=int(done["bytes"]),
            status=str(done["status"]),
            error=done.get("error"),
            events_dropped=int(done.get("events_dropped", 0)),
            summary=dict(done.get("summary", {})),
        )
        self._result = res
        if res.error and raise_on_error:
            raise LogError(res.error)
        return res

    def join(self, timeout: float | None = None) -> int | None:
        try:
            return self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        finally:
            if self._proc.poll() is not None:
                for stream in (self._proc.stdin, self._proc.stdout):
                    if stream is not None:
                        with contextlib.suppress(OSError):
                            stream.close()

    def terminate(self) -> None:
        """SIGTERM: the writer writes what was handed off and closes the file (status ``aborted``)."""
        if self._proc.poll() is None:
            self._proc.terminate()

    def kill(self) -> None:
        """Kill the writer process outright (what was flushed stays on disk for `labd logs recover`)."""
        if self._proc.poll() is None:
            self._proc.kill()
        self.join(timeout=10.0)

    def __enter__(self) -> WriterHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.alive:
            self.abort()


def start_writer_process(
    path: str | Path,
    ring: TickRing | str,
    *,
    metadata: Mapping[str, Any],
    config: Mapping[str, Any] | LabConfig,
    params: Mapping[str, Any] | None = None,
    expected_ticks: int = 0,
    start_unix_ns: int | None = None,
    timeout: float = _START_TIMEOUT_S,
) -> WriterHandle:
    """Start the writer for one run; returns when the file is open and its header is written.

    ``ring``: the run's :class:`TickRing` (or its name); ``metadata``: run facts (run_id, kind,
    backend, rate_hz …; non-string values are stored as JSON) written as the ``labd`` metadata with the
    labd version; ``config``: the full resolved config (a :class:`LabConfig` or its plain-data form);
    ``params``: the parameter set in use (default: the config's ``rig.plant``). Raises
    :class:`LogError` for an unwritable path or a full disk.
    """
    ring_name = ring.name if isinstance(ring, TickRing) else str(ring)
    config_data: dict[str, Any] = config.to_toml_dict() if isinstance(config, LabConfig) else dict(config)
    p = check_log_path(path, expected_ticks=expected_ticks)
    chunk_size = int(config_data.get("log", {}).get("chunk_size_bytes", 262144))
    if params is None:
        params = default_params(config_data)
    start = {
        "cmd": "start",
        "path": str(p),
        "ring": ring_name,
        "metadata": {str(k): _meta_str(v) for k, v in metadata.items()},
        "config": config_data,
        "params": dict(params) if params is not None else None,
        "chunk_size_bytes": chunk_size,
        "start_unix_ns": time.time_ns() if start_unix_ns is None else int(start_unix_ns),
    }
    env = dict(os.environ)
    # the child must import the same labd as the parent, installed or not
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "logs.writer"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            close_fds=True,
            start_new_session=False,
        )
    except OSError as err:
        raise LogError(f"cannot start the log writer process: {err}") from err
    handle = WriterHandle(proc, p, ring_name)
    try:
        handle._send(start)
        handle._wait_for("ready", timeout)
    except LogError:
        handle.kill()
        raise
    return handle


# ------------------------------------------------------------------------------------------------
# the child process


class _WriterProcess:
    def __init__(self, start: dict[str, Any]) -> None:
        self.path = Path(start["path"])
        self.ring = TickRing.attach(start["ring"])
        self.file = TickLogFile(
            self.path,
            self.ring.schema,
            chunk_size_bytes=int(start["chunk_size_bytes"]),
            start_unix_ns=int(start["start_unix_ns"]),
        )
        self.failed: str | None = None
        self.pending_events: list[RingEvent] = []
        self.ticks_seen = 0  # ticks popped from the ring (written, or discarded after a failure)
        self.block = max(64, self.file.chunk_size_bytes // self.ring.dtype.itemsize)  # a chunk's worth
        labd_meta = {
            "labd_version": __version__,
            "tick_schema": "labd.Tick",
            "tick_fields": ",".join(self.ring.schema.names),
            "rig": self.ring.schema.rig,
            "tick_schema_version": str(self.ring.schema.version),
            "run_start_unix_ns": str(start["start_unix_ns"]),
            **start["metadata"],
        }
        config = start.get("config") or {}
        params = start.get("params")
        self.file.add_metadata("labd", labd_meta)
        self.file.add_metadata("config", json_metadata(config))
        self.file.add_attachment("config.json", "application/json", json.dumps(config, indent=2).encode())
        if params is not None:
            self.file.add_metadata("params", json_metadata(params))
            self.file.add_attachment("params.json", "application/json", json.dumps(params, indent=2).encode())
        self.ring.set_writer_state(WRITER_RUNNING, 0)

    def drain_once(self) -> int:
        """Move what the ring holds into the file; returns the number of ticks popped."""
        # ticks first: an event pushed meanwhile lies beyond this block and waits for the next one
        block = self.ring.pop(self.block)
        self.pending_events.extend(self.ring.pop_events())
        n = len(block)
        if self.failed is None:
            try:
                self._write(block)
                if self.file.chunk_age_s > MAX_CHUNK_AGE_S:
                    self.file.flush_chunk()
            except OSError as err:
                self._fail(err)
        self.ticks_seen += n
        return n

    def _write(self, block: np.ndarray) -> None:
        first = self.ticks_seen
        end = first + len(block)
        i = 0
        while self.pending_events and self.pending_events[0].tick <= end:
            ev = self.pending_events.pop(0)
            cut = max(0, min(len(block), ev.tick - first))
            if cut > i:
                self.file.add_ticks(block[i:cut])
                i = cut
            self.file.add_event(ev.kind, ev.payload, tick=ev.tick, t_ns=ev.t_ns, wall_ns=ev.wall_ns)
        if i < len(block):
            self.file.add_ticks(block[i:])
        self.ring.set_writer_state(WRITER_RUNNING, self.file.ticks_written)

    def _fail(self, err: OSError) -> None:
        what = "the disk is full" if err.errno == 28 else (err.strerror or str(err))
        self.failed = (
            f"writing the log {self.path} failed: {what} (errno {err.errno}); "
            f"{self.file.ticks_written} ticks were handed to the file; the complete chunks before the "
            f"failure are kept — run `labd logs recover {self.path}`"
        )
        self.ring.set_writer_state(WRITER_FAILED, self.file.ticks_written)
        self.file.close_unfinished()
        _say({"event": "error", "message": self.failed})

    def drain_all(self) -> None:
        while self.drain_once():
            pass
        # events after the last tick
        if self.failed is None:
            try:
                self._write(self.ring.pop(0))
                for ev in self.pending_events:
                    self.file.add_event(ev.kind, ev.payload, tick=ev.tick, t_ns=ev.t_ns, wall_ns=ev.wall_ns)
                self.pending_events.clear()
            except OSError as err:
                self._fail(err)

    def finish(self, summary: dict[str, Any], status: str) -> None:
        self.drain_all()
        summary = dict(summary)
        summary["ticks_logged"] = self.file.ticks_written
        summary.setdefault("log_status", status)
        if self.ring.events_dropped:
            summary["events_dropped"] = self.ring.events_dropped
        stats = None
        if self.failed is None:
            try:
                stats = self.file.finish(json_metadata(summary))
            except OSError as err:
                self._fail(err)
        self.ring.set_writer_state(
            WRITER_DONE if self.failed is None else WRITER_FAILED, self.file.ticks_written
        )
        _say(
            {
                "event": "done",
                "status": "failed" if self.failed else status,
                "error": self.failed,
                "ticks_logged": self.file.ticks_written,
                "events_logged": self.file.events_written,
                "events_dropped": self.ring.events_dropped,
                "chunks": stats.chunks if stats else 0,
                "bytes": stats.bytes if stats else self.file.last_good_offset,
                "summary": summary,
            }
        )

    def run(self, fd: int, buf: bytes) -> None:
        stop = {"flag": False}

        def on_term(signum: int, frame: object) -> None:
            stop["flag"] = True

        signal.signal(signal.SIGTERM, on_term)
        producer_dead_at: float | None = None
        while True:
            if stop["flag"]:
                self.finish({"status": "aborted", "reason": "the log writer was terminated"}, "aborted")
                return
            ready, _, _ = select.select([fd], [], [], 0.0 if producer_dead_at is None else 0.05)
            if ready:
                data = os.read(fd, 1 << 20)
                if not data:  # the parent went away without finishing
                    self._finish_orphaned()
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    msg = json.loads(line)
                    status = "ok" if producer_dead_at is None else "producer_died"
                    if msg.get("cmd") == "finish":
                        self.finish(msg.get("summary") or {}, status)
                        return
                    if msg.get("cmd") == "abort":
                        reason = "aborted by the run manager"
                        self.finish({"status": "aborted", "reason": reason}, "aborted")
                        return
            if producer_dead_at is not None:
                # the producer is gone and everything it handed off is written; give the parent (the
                # run manager) time to send its own summary, which says more than ours can
                if time.monotonic() - producer_dead_at > PARENT_GRACE_S:
                    self._finish_orphaned()
                    return
                continue
            if self.drain_once() >= self.block:
                continue  # a backlog: keep going without sleeping
            if not self.ring.producer_alive():
                self.drain_all()
                if self.failed is None:
                    try:
                        self.file.flush_chunk()  # on disk now, whatever happens next
                    except OSError as err:
                        self._fail(err)
                producer_dead_at = time.monotonic()
                continue
            time.sleep(POLL_S)

    def _finish_orphaned(self) -> None:
        producer_dead = not self.ring.producer_alive()
        status = "producer_died" if producer_dead else "abandoned"
        reason = (
            f"the loop process (pid {self.ring.producer_pid}) died; everything it handed off was written"
            if producer_dead
            else "the process that started the writer went away without finishing the run"
        )
        self.finish({"status": status, "reason": reason, "ticks": self.ring.produced}, status)
        # whoever created the ring may be gone too; removing the name is harmless to processes that
        # still map it (a live producer keeps its mapping) and unlink is idempotent
        self.ring.unlink()


def _meta_str(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, default=_json_default)


def _say(msg: dict[str, Any]) -> None:
    try:
        sys.stdout.write(json.dumps(msg, default=_json_default) + "\n")
        sys.stdout.flush()
    except (BrokenPipeError, OSError):
        pass  # the parent is gone; the file is what matters


def _json_default(obj: object) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "value"):
        return obj.value
    return str(obj)


def _stay_out_of_the_loops_way(config: dict[str, Any]) -> None:
    """The writer must never compete with the loop: ordinary scheduling, lower priority, other CPUs.

    A child inherits its parent's CPU affinity and scheduling policy, so a writer started by a
    SCHED_FIFO loop pinned to CPU n would otherwise run at real-time priority on that same CPU.
    """
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(5)
    loop_cpu = (config.get("loop") or {}).get("cpu")
    with contextlib.suppress(OSError, AttributeError, TypeError):
        cpus = set(range(os.cpu_count() or 1))
        others = cpus - {int(loop_cpu)} if loop_cpu is not None else cpus
        os.sched_setaffinity(0, others or cpus)


def _main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the run manager, which finishes us
    fd = sys.stdin.fileno()
    buf = b""
    while b"\n" not in buf:
        data = os.read(fd, 1 << 20)
        if not data:
            return 1
        buf += data
    line, buf = buf.split(b"\n", 1)
    start = json.loads(line)
    _stay_out_of_the_loops_way(start.get("config") or {})
    try:
        proc = _WriterProcess(start)
    except (OSError, LogError, ValueError) as err:
        _say({"event": "fatal", "message": f"cannot write the log {start.get('path')}: {err}"})
        return 1
    _say({"event": "ready"})
    proc.run(fd, buf)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
