"""The MCAP log writer process: fed by a :class:`~logs.ring.TickRing`, never on the loop's thread.

Started by :func:`logs.writer.start_writer_process` as ``python -m logs.writer_process``. It drains the
ring every few milliseconds, encodes whole blocks of ticks (:mod:`logs.mcapfile`) and writes zstd
chunks; on ``finish`` it drains the rest, writes the summary as metadata and closes the file.

When the producer (the loop process) dies — kill -9 included — or the process that started the
writer goes away, the writer drains everything already handed off, writes a summary with status
``producer_died`` / ``abandoned`` and finishes a readable file, then removes the ring. When a write
fails (disk full, file size limit, I/O error) the writer publishes ``WRITER_FAILED`` in the ring header
(the loop checks it every tick and faults), cuts the file back to its last complete chunk (readable
after ``labd logs recover``), keeps draining the ring so the producer never overflows, and reports the
error to :meth:`logs.writer.WriterHandle.finish`.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from labd.core import __version__
from labd.core.errors import LogError
from logs.mcapfile import TickLogFile, json_metadata
from logs.ring import WRITER_DONE, WRITER_FAILED, WRITER_RUNNING, RingEvent, TickRing
from logs.writer import json_default

#: the writer sleeps this long when the ring is empty (the ring holds seconds of ticks)
POLL_S = 0.01
#: a chunk is written at least this often, so a killed writer loses at most this much
MAX_CHUNK_AGE_S = 0.5
#: after the producer died, how long the writer waits for the parent's summary before finishing alone
PARENT_GRACE_S = 10.0
#: after the parent went away, how long the writer keeps draining a producer that still runs (a loop
#: process whose owner died stops within a few ticks, and its last ticks and fault are in the ring)
PRODUCER_GRACE_S = 5.0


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
        self.parent_pid = os.getppid()
        self.parent = process_name(self.parent_pid)  # read now: once it is gone, /proc cannot say
        self.pending_events: list[RingEvent] = []
        self.faults: list[dict[str, Any]] = []  # the "fault" events written: an orphan's summary lists them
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
            self._add_event(ev)
        if i < len(block):
            self.file.add_ticks(block[i:])
        self.ring.set_writer_state(WRITER_RUNNING, self.file.ticks_written)

    def _add_event(self, ev: RingEvent) -> None:
        self.file.add_event(ev.kind, ev.payload, tick=ev.tick, t_ns=ev.t_ns, wall_ns=ev.wall_ns)
        if ev.kind == "fault" and isinstance(ev.payload, dict):
            self.faults.append(ev.payload)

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
                    self._add_event(ev)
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
        parent_gone_at: float | None = None
        while True:
            if stop["flag"]:
                self.finish({"status": "aborted", "reason": "the log writer was terminated"}, "aborted")
                return
            if parent_gone_at is not None:
                pushing = self.ring.producer_alive() or self.ring.pusher_alive()
                if not pushing or time.monotonic() - parent_gone_at > PRODUCER_GRACE_S:
                    self._finish_orphaned(parent_gone=True)
                    return
                ready: list[int] = []
            else:
                ready, _, _ = select.select([fd], [], [], 0.0 if producer_dead_at is None else 0.05)
            if ready:
                data = os.read(fd, 1 << 20)
                if not data:
                    # the parent went away without finishing. A producer that still runs (a loop process
                    # whose owner died) stops within a few ticks: its last ticks and its fault follow
                    parent_gone_at = time.monotonic()
                    if producer_dead_at is not None:
                        self._finish_orphaned(parent_gone=True)
                        return
                    continue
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
                    self._finish_orphaned(parent_gone=False)
                    return
                continue
            if self.drain_once() >= self.block:
                continue  # a backlog: keep going without sleeping
            if not (self.ring.producer_alive() or self.ring.pusher_alive()):
                self.drain_all()
                if self.failed is None:
                    try:
                        self.file.flush_chunk()  # on disk now, whatever happens next
                    except OSError as err:
                        self._fail(err)
                producer_dead_at = time.monotonic()
                continue
            if parent_gone_at is None:
                select.select([fd], [], [], POLL_S)  # the owner's finish wakes it at once (a run's end)
            else:
                time.sleep(POLL_S)  # the pipe is at its end: it would wake at once, every time

    def _finish_orphaned(self, *, parent_gone: bool = False) -> None:
        """Finish alone, saying who went away: the writer's parent (``labd serve``, ``labd run`` …,
        named from its command line at start) or the loop process that fed the ring."""
        self.drain_all()  # the faults below include those of the last events
        producer_dead = not (self.ring.producer_alive() or self.ring.pusher_alive())
        producer = self.ring.pusher_pid or self.ring.producer_pid
        status = "producer_died" if producer_dead else "abandoned"
        if not parent_gone:
            reason = f"the loop process (pid {producer}) died; everything it handed off was written"
        elif producer == self.parent_pid:
            reason = (
                f"{self.parent}, which ran the loop and started the writer, died; "
                "everything it handed off was written"
            )
        else:
            reason = f"{self.parent}, which started the writer, went away without finishing the run"
            if not producer_dead:
                reason += f"; its loop process (pid {producer}) still ran {PRODUCER_GRACE_S:g} s later"
            else:
                reason += f"; its loop process (pid {producer}) stopped; everything it handed off was written"
        summary: dict[str, Any] = {"status": status, "reason": reason, "ticks": self.ring.produced}
        if self.faults:
            summary["faults"] = list(self.faults)  # the loop's own verdict (owner_died …), as it logged it
        self.finish(summary, status)
        # whoever created the ring may be gone too; removing the name is harmless to processes that
        # still map it (a live producer keeps its mapping) and unlink is idempotent
        self.ring.unlink()


def process_name(pid: int) -> str:
    """``labd serve (pid 123)`` from the process's command line (``python -m labd.cli serve …``)."""
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().decode("utf-8", "replace").split("\0")
    except OSError:
        return f"process {pid}"
    args = [a for a in args if a]
    if args and Path(args[0]).name.startswith("python"):
        args = args[1:]
        if args[:1] == ["-m"]:
            args = args[1:]
    if not args or args[0] == "-c":
        return f"process {pid}"
    program = Path(args[0]).name
    if program in ("labd", "labd.cli", "cli.py"):
        command = next((a for a in args[1:] if not a.startswith("-")), "")
        return f"labd {command} (pid {pid})".replace("  ", " ")
    return f"{program[:40]} (pid {pid})"


def _say(msg: dict[str, Any]) -> None:
    try:
        sys.stdout.write(json.dumps(msg, default=json_default) + "\n")
        sys.stdout.flush()
    except (BrokenPipeError, OSError):
        pass  # the parent is gone; the file is what matters


def _stay_out_of_the_loops_way(loop_cpu: int | None) -> None:
    """The writer must never compete with the loop: ordinary scheduling, lower priority, other CPUs.

    A child inherits its parent's CPU affinity and scheduling policy, so a writer started by a
    SCHED_FIFO loop pinned to CPU n would otherwise run at real-time priority on that same CPU.
    """
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(5)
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
    _stay_out_of_the_loops_way(start.get("avoid_cpu"))
    try:
        proc = _WriterProcess(start)
    except (OSError, LogError, ValueError) as err:
        _say({"event": "fatal", "message": f"cannot write the log {start.get('path')}: {err}"})
        return 1
    _say({"event": "ready"})
    proc.run(fd, buf)
    if proc.file.finished:
        # written, closed and answered: exit now instead of tearing the interpreter down (numpy and
        # all, some 30 ms), which the command that waits for this exit (a fast run's end) would wait for
        with contextlib.suppress(OSError, ValueError):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(0)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
