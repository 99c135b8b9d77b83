"""The hand-off between the loop and the log writer: a preallocated shared-memory ring of tick records.

One producer (the loop process) pushes one record of the rig's :class:`~logs.record.TickSchema` per tick; one
consumer (the writer process) pops blocks of them. The producer never blocks and never waits for the
consumer: a push is one ``struct.pack_into`` into shared memory plus two counter stores (≈1 µs). Rare
events (run start/stop, faults, e-stop, overrun warnings) go into a small separate slot area.

The ring lives in a POSIX shared-memory file (``/dev/shm/<name>``). It is mapped directly with
``mmap`` rather than through :class:`multiprocessing.shared_memory.SharedMemory` because on Python 3.11
every process that *attaches* to a ``SharedMemory`` registers it with the shared resource tracker, so
the consumer attaching would either unlink the ring under the producer's feet when it exits or make
the tracker print spurious tracebacks; here the creator owns the name and whoever finishes last unlinks.

Memory ordering: the producer stores the record, then the ``produced`` counter; the consumer loads
``produced``, then the records. Both counters are aligned 8-byte words written with single stores;
x86-64 keeps stores (and loads) in program order, which is all this single-producer/single-consumer
protocol needs.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import secrets
import select
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from labd.core.errors import LogError
from logs.record import TickSchema

_SHM_DIR = Path("/dev/shm") if Path("/dev/shm").is_dir() else None
_MAGIC = 0x4C41424452494E47  # "LABDRING"
_LAYOUT_VERSION = 2  # 2: the tick schema (JSON) travels in the ring, after the header

# header word indices (int64 words; the hot counters each sit on their own 64-byte cache line)
_W_MAGIC, _W_VERSION, _W_CAPACITY, _W_RECORD_SIZE, _W_EVENT_SLOTS, _W_EVENT_SLOT_SIZE = range(6)
_W_SCHEMA_LEN = 6
_W_PRODUCED = 8
_W_CONSUMED = 16
_W_PRODUCER_PID, _W_HEARTBEAT_NS, _W_PRODUCER_DONE, _W_PUSHER_PID = 24, 25, 26, 27
_W_EVENTS_PRODUCED, _W_EVENTS_DROPPED = 32, 33
_W_EVENTS_CONSUMED = 40
_W_WRITER_PID, _W_WRITER_STATE, _W_WRITER_TICKS = 48, 49, 50
_HEADER_WORDS = 64
_HEADER_BYTES = _HEADER_WORDS * 8
_SCHEMA_BYTES = 32768  # room for the schema's JSON (a cart's is ~2 KiB)

#: writer states published in the ring header (readable by the loop every tick at no cost)
WRITER_STARTING, WRITER_RUNNING, WRITER_DONE, WRITER_FAILED = 0, 1, 2, 3

_EVENT_SLOTS = 256
_EVENT_SLOT_SIZE = 4096
_EVENT_HEAD = struct.Struct("<Iiqqq")  # json length, reserved, tick index, t_ns, wall-clock ns
_EVENT_MAX_JSON = _EVENT_SLOT_SIZE - _EVENT_HEAD.size


def record_struct(schema: TickSchema) -> struct.Struct:
    """The packed layout of one record (the schema's dtype, field by field)."""
    return struct.Struct("<" + "".join("q" if t == "i8" else "d" for _, t in schema.fields))


#: seconds of ticks the default ring holds; the writer drains every few ms, so this is a wide margin
DEFAULT_RING_SECONDS = 4.0


def capacity_for(rate_hz: float, seconds: float = DEFAULT_RING_SECONDS) -> int:
    """A ring capacity (ticks) holding ``seconds`` of ticks at ``rate_hz`` (at least 4096 ticks)."""
    return max(4096, int(rate_hz * seconds) + 1)


@dataclass(frozen=True, slots=True)
class RingEvent:
    """One rare event handed over beside the ticks."""

    kind: str  # "run_start", "run_stop", "fault", "estop", "overrun", …
    payload: dict[str, Any]
    tick: int  # number of ticks pushed before the event (the event happened after tick `tick - 1`)
    t_ns: int  # t_ns of the last tick pushed before the event (0 before the first tick)
    wall_ns: int  # host wall-clock time of the push


class TickRing:
    """Shared-memory single-producer/single-consumer ring of tick records plus an event area."""

    def __init__(self, name: str, fd: int, size: int, *, owner: bool) -> None:
        self._name = name
        self._owner = owner
        self._closed = False
        self._writer_watch = _PidWatch()
        try:
            self._mmap = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self._hdr = memoryview(self._mmap)[:_HEADER_BYTES].cast("q")
        if self._hdr[_W_MAGIC] != _MAGIC or self._hdr[_W_VERSION] != _LAYOUT_VERSION:
            self._release()
            raise LogError(f"shared memory {name!r} is not a labd tick ring")
        self._capacity = int(self._hdr[_W_CAPACITY])
        self._rec_size = int(self._hdr[_W_RECORD_SIZE])
        schema_len = int(self._hdr[_W_SCHEMA_LEN])
        try:
            raw = bytes(self._mmap[_HEADER_BYTES : _HEADER_BYTES + schema_len])
            self.schema = TickSchema.from_json(raw.decode())
        except (ValueError, KeyError, UnicodeDecodeError) as err:
            self._release()
            raise LogError(f"tick ring {name!r} carries no readable tick schema: {err}") from err
        self.dtype = self.schema.dtype
        if self._rec_size != self.dtype.itemsize:
            self._release()
            raise LogError(
                f"tick ring {name!r} holds {self._rec_size}-byte records, its schema says "
                f"{self.dtype.itemsize} (different labd versions?)"
            )
        self._records_off = _HEADER_BYTES + _SCHEMA_BYTES
        events_off = self._records_off + self._capacity * self._rec_size
        self._records = np.ndarray(
            (self._capacity,), dtype=self.dtype, buffer=self._mmap, offset=self._records_off
        )
        self._events_off = events_off
        self._pack_into = record_struct(self.schema).pack_into
        # producer-side caches (valid in the producing process only)
        self._produced = int(self._hdr[_W_PRODUCED])
        self._room_until = 0  # the first push takes the slow path: claims the ring, reads the room
        self._pid = os.getpid()
        self._is_producer = int(self._hdr[_W_PRODUCER_PID]) == self._pid

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def create(cls, capacity_ticks: int, schema: TickSchema) -> TickRing:
        """A ring for ``capacity_ticks`` records of ``schema``; the creating process is the producer."""
        if not isinstance(capacity_ticks, int) or capacity_ticks < 16:
            raise LogError(f"tick ring capacity {capacity_ticks!r} must be an integer >= 16 ticks")
        schema_json = schema.to_json().encode()
        if len(schema_json) > _SCHEMA_BYTES:
            raise LogError(f"tick schema of rig {schema.rig!r}: {len(schema_json)} B, too large for the ring")
        rec_size = schema.dtype.itemsize
        size = _HEADER_BYTES + _SCHEMA_BYTES + capacity_ticks * rec_size + _EVENT_SLOTS * _EVENT_SLOT_SIZE
        name = f"labd-ring-{os.getpid()}-{secrets.token_hex(4)}"
        path = _shm_path(name)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
            os.ftruncate(fd, size)
        except OSError as err:
            raise LogError(f"cannot allocate the log hand-off ring ({size} bytes at {path}): {err}") from err
        header = np.zeros(_HEADER_WORDS, dtype="<i8")
        words = [_W_MAGIC, _W_VERSION, _W_CAPACITY, _W_RECORD_SIZE, _W_EVENT_SLOTS, _W_EVENT_SLOT_SIZE]
        header[words] = (_MAGIC, _LAYOUT_VERSION, capacity_ticks, rec_size, _EVENT_SLOTS, _EVENT_SLOT_SIZE)
        header[_W_SCHEMA_LEN] = len(schema_json)
        header[_W_PRODUCER_PID] = os.getpid()
        header[_W_HEARTBEAT_NS] = time.monotonic_ns()
        os.pwrite(fd, header.tobytes(), 0)
        os.pwrite(fd, schema_json, _HEADER_BYTES)
        # touch every page now, so no tick ever pays for a page fault
        try:
            return cls(name, fd, size, owner=True)._prefault()
        except BaseException:
            os.unlink(path)
            raise

    @classmethod
    def attach(cls, name: str, *, push_for_registered_producer: bool = False) -> TickRing:
        """Map an existing ring by its :attr:`name` (in the consumer, or a producer process).

        A process that pushes normally registers itself as the producer whose liveness the writer
        watches. With ``push_for_registered_producer`` it pushes on behalf of the process already
        registered (the run's owner), so if this process dies the writer waits for the owner to
        finish the log with the run's summary instead of finishing it alone.
        """
        path = _shm_path(name)
        try:
            fd = os.open(path, os.O_RDWR)
            size = os.fstat(fd).st_size
        except FileNotFoundError as err:
            raise LogError(f"tick ring {name!r} does not exist (its creator has finished?)") from err
        except OSError as err:
            raise LogError(f"cannot open tick ring {name!r}: {err}") from err
        if size < _HEADER_BYTES:
            os.close(fd)
            raise LogError(f"shared memory {name!r} is not a labd tick ring")
        ring = cls(name, fd, size, owner=False)
        if push_for_registered_producer:
            ring._is_producer = True
            ring._hdr[_W_PUSHER_PID] = os.getpid()  # so a writer whose owner died drains our last ticks
        return ring

    def _prefault(self) -> TickRing:
        step = mmap.PAGESIZE
        view = np.ndarray((len(self._mmap),), dtype=np.uint8, buffer=self._mmap)
        view[self._records_off :: step] = 0  # the records and events (the schema is already written)
        return self

    # --- identity and counters (readable from any process) -------------------------------------
    @property
    def name(self) -> str:
        return self._name

    @property
    def capacity(self) -> int:
        return self._capacity

    @property
    def produced(self) -> int:
        """Ticks pushed so far."""
        return int(self._hdr[_W_PRODUCED])

    @property
    def consumed(self) -> int:
        """Ticks popped by the writer so far."""
        return int(self._hdr[_W_CONSUMED])

    @property
    def backlog(self) -> int:
        return int(self._hdr[_W_PRODUCED]) - int(self._hdr[_W_CONSUMED])

    @property
    def events_dropped(self) -> int:
        return int(self._hdr[_W_EVENTS_DROPPED])

    @property
    def producer_pid(self) -> int:
        return int(self._hdr[_W_PRODUCER_PID])

    @property
    def pusher_pid(self) -> int:
        """The process pushing on the registered producer's behalf (0: none)."""
        return int(self._hdr[_W_PUSHER_PID])

    @property
    def heartbeat_ns(self) -> int:
        """``time.monotonic_ns()`` of the producer's last push (the monotonic clock is system-wide)."""
        return int(self._hdr[_W_HEARTBEAT_NS])

    @property
    def producer_done(self) -> bool:
        return bool(self._hdr[_W_PRODUCER_DONE])

    def producer_alive(self) -> bool:
        """Whether the producing process still exists (a zombie counts as dead)."""
        return _pid_alive(int(self._hdr[_W_PRODUCER_PID]))

    def pusher_alive(self) -> bool:
        """Whether a process that pushes on the registered producer's behalf (the loop process) lives."""
        pid = int(self._hdr[_W_PUSHER_PID])
        return pid > 0 and _pid_alive(pid)

    # --- producer side ---------------------------------------------------------------------------
    def push(self, values: Sequence[float | int]) -> None:
        """Hand over one tick record, values in schema order. Never blocks.

        Raises :class:`LogError` when the ring is full (the writer has fallen ``capacity`` ticks
        behind or died).
        """
        n = self._produced
        if n >= self._room_until:
            if not self._is_producer:
                self._claim_producer()
            self._room_until = int(self._hdr[_W_CONSUMED]) + self._capacity
            if n >= self._room_until:
                raise LogError(
                    f"log hand-off ring overflow: the log writer is {self._capacity} ticks behind "
                    f"(ring {self._name}, {n} pushed, {n - self._capacity} written); "
                    "the writer is stalled or dead"
                )
        try:
            self._pack_into(self._mmap, self._records_off + (n % self._capacity) * self._rec_size, *values)
        except struct.error as err:
            raise LogError(
                f"tick record does not match the {self.schema.rig} schema "
                f"({len(self.schema.fields)} values): {err}"
            ) from err
        n += 1
        self._produced = n
        hdr = self._hdr
        hdr[_W_PRODUCED] = n
        hdr[_W_HEARTBEAT_NS] = time.monotonic_ns()

    def push_event(self, kind: str, payload: dict[str, Any] | None = None) -> None:
        """Hand over one rare event (JSON-serialisable payload, ≤ 4 KiB encoded). Never blocks.

        When the event area is full the event is counted in :attr:`events_dropped` (the writer logs
        the count) rather than failing the run.
        """
        if not self._is_producer:
            self._claim_producer()
        text = json.dumps({"kind": str(kind), "payload": payload or {}}, default=_json_default).encode()
        if len(text) > _EVENT_MAX_JSON:
            text = json.dumps(
                {
                    "kind": str(kind),
                    "payload": {
                        "truncated": True,
                        "text": text[: _EVENT_MAX_JSON // 2].decode(errors="replace"),
                    },
                }
            ).encode()[:_EVENT_MAX_JSON]
        hdr = self._hdr
        k = int(hdr[_W_EVENTS_PRODUCED])
        if k - int(hdr[_W_EVENTS_CONSUMED]) >= _EVENT_SLOTS:
            hdr[_W_EVENTS_DROPPED] = int(hdr[_W_EVENTS_DROPPED]) + 1
            return
        n = self._produced
        t_ns = int(self._records["t_ns"][(n - 1) % self._capacity]) if n > 0 else 0
        off = self._events_off + (k % _EVENT_SLOTS) * _EVENT_SLOT_SIZE
        _EVENT_HEAD.pack_into(self._mmap, off, len(text), 0, n, t_ns, time.time_ns())
        self._mmap[off + _EVENT_HEAD.size : off + _EVENT_HEAD.size + len(text)] = text
        hdr[_W_EVENTS_PRODUCED] = k + 1

    def mark_producer_done(self) -> None:
        """Tell the consumer no more ticks will come (optional; finish() on the writer says it too)."""
        self._hdr[_W_PRODUCER_DONE] = 1

    def _claim_producer(self) -> None:
        self._hdr[_W_PRODUCER_PID] = os.getpid()
        self._hdr[_W_HEARTBEAT_NS] = time.monotonic_ns()
        self._is_producer = True

    # --- consumer side ---------------------------------------------------------------------------
    def pop(self, max_n: int) -> np.ndarray:
        """Up to ``max_n`` of the oldest unconsumed records, as an array of the schema's dtype (a copy)."""
        hdr = self._hdr
        consumed = int(hdr[_W_CONSUMED])
        n = min(int(hdr[_W_PRODUCED]) - consumed, max_n)
        if n <= 0:
            return np.empty(0, dtype=self.dtype)
        start = consumed % self._capacity
        if start + n <= self._capacity:
            out = self._records[start : start + n].copy()
        else:
            first = self._capacity - start
            out = np.concatenate((self._records[start:], self._records[: n - first]))
        hdr[_W_CONSUMED] = consumed + n
        return out

    # --- observers: read without consuming (the dashboard, the Foxglove stream) -------------------
    def latest(self, max_n: int) -> np.ndarray:
        """The newest ``max_n`` records (fewer early in a run), oldest first, as a copy.

        Never consumes, never writes the header: the writer still gets every tick and the producer
        never notices the read.
        """
        records, _ = self.since(int(self._hdr[_W_PRODUCED]) - max_n, max_n)
        return records

    def since(self, index: int, max_n: int) -> tuple[np.ndarray, int]:
        """Records from tick ``index`` on (at most the newest ``max_n``) and the index to ask for next.

        A reader that falls behind skips ahead: records the producer may already have overwritten are
        dropped, never returned torn.
        """
        produced = int(self._hdr[_W_PRODUCED])
        first = max(index, produced - max_n, produced + 1 - self._capacity, 0)
        n = produced - first
        if n <= 0:
            return np.empty(0, dtype=self._records.dtype), max(index, produced)
        start = first % self._capacity
        if start + n <= self._capacity:
            out = self._records[start : start + n].copy()
        else:
            head = self._capacity - start
            out = np.concatenate((self._records[start:], self._records[: n - head]))
        # the slot of tick k is reused by tick k + capacity, and the producer may be writing the tick
        # after the newest counted one: drop any record whose slot was (or is being) reused meanwhile
        overwritten = int(self._hdr[_W_PRODUCED]) + 1 - self._capacity - first
        if overwritten > 0:
            out = out[overwritten:]
        return out, produced

    def pop_events(self) -> list[RingEvent]:
        """Every event handed over since the last call, oldest first."""
        hdr = self._hdr
        k = int(hdr[_W_EVENTS_CONSUMED])
        end = int(hdr[_W_EVENTS_PRODUCED])
        out: list[RingEvent] = []
        while k < end:
            off = self._events_off + (k % _EVENT_SLOTS) * _EVENT_SLOT_SIZE
            length, _, tick, t_ns, wall_ns = _EVENT_HEAD.unpack_from(self._mmap, off)
            raw = bytes(self._mmap[off + _EVENT_HEAD.size : off + _EVENT_HEAD.size + length])
            try:
                obj = json.loads(raw)
                kind, payload = str(obj["kind"]), dict(obj["payload"])
            except (ValueError, KeyError, TypeError):
                kind, payload = "corrupt_event", {"raw": raw.decode(errors="replace")}
            out.append(RingEvent(kind, payload, tick, t_ns, wall_ns))
            k += 1
        hdr[_W_EVENTS_CONSUMED] = k
        return out

    # --- writer status (set by the writer, read by the loop) -----------------------------------
    @property
    def writer_state(self) -> int:
        """One of WRITER_STARTING, WRITER_RUNNING, WRITER_DONE, WRITER_FAILED."""
        return int(self._hdr[_W_WRITER_STATE])

    @property
    def writer_failed(self) -> bool:
        return int(self._hdr[_W_WRITER_STATE]) == WRITER_FAILED

    @property
    def writer_ticks(self) -> int:
        """Ticks the writer has encoded into the file so far."""
        return int(self._hdr[_W_WRITER_TICKS])

    @property
    def writer_pid(self) -> int:
        return int(self._hdr[_W_WRITER_PID])

    def writer_alive(self) -> bool:
        """Whether the writer process still exists (a pidfd polled, ~0.3 µs; the loop asks every ~100 ms).

        False before the writer has started. A writer killed outright never sets WRITER_FAILED; this
        is how the loop tells, long before the ring would overflow.
        """
        return self._writer_watch.alive(int(self._hdr[_W_WRITER_PID]))

    def set_writer_state(self, state: int, ticks_written: int | None = None) -> None:
        self._hdr[_W_WRITER_PID] = os.getpid()
        if ticks_written is not None:
            self._hdr[_W_WRITER_TICKS] = ticks_written
        self._hdr[_W_WRITER_STATE] = state

    # --- lifetime ----------------------------------------------------------------------------------
    def close(self) -> None:
        """Unmap the ring in this process (idempotent). The name stays until :meth:`unlink`."""
        if self._closed:
            return
        self._closed = True
        self._release()

    def _release(self) -> None:
        # the numpy view and the cast memoryview hold exports of the mmap; drop them before closing
        self._records = np.empty(0, dtype=np.uint8)
        self._hdr.release()
        self._writer_watch.close()
        # BufferError: a caller still holds a view; the mapping goes when that view does
        with contextlib.suppress(BufferError):
            self._mmap.close()

    def unlink(self) -> None:
        """Remove the ring's name (idempotent); processes that mapped it keep their mapping."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(_shm_path(self._name))

    def __enter__(self) -> TickRing:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
        if self._owner:
            self.unlink()

    def __repr__(self) -> str:
        return f"TickRing({self._name!r}, capacity={self._capacity})"


def _shm_path(name: str) -> str:
    if "/" in name or not name:
        raise LogError(f"invalid tick ring name {name!r}")
    base = _SHM_DIR if _SHM_DIR is not None else Path(os.environ.get("TMPDIR", "/tmp"))
    return str(base / name)


class _PidWatch:
    """Whether one process lives, asked often: a pidfd opened once and polled (about 0.3 µs), where
    reading ``/proc/<pid>/stat`` of another process costs about 40 µs in the loop, every tenth of a
    second a spike in its work per tick. The pidfd turns readable when the process exits, zombie
    included, and never names a later process that reuses the pid. Without pidfds (Linux < 5.3):
    :func:`_pid_alive` each time."""

    def __init__(self) -> None:
        self._pid = 0
        self._opener = 0  # the process that opened the pidfd: a forked child opens its own
        self._fd = -1
        self._poll: Any = None
        self._fallback = not hasattr(os, "pidfd_open")

    def alive(self, pid: int) -> bool:
        if pid <= 0:
            return False
        if self._fallback:
            return _pid_alive(pid)
        if pid != self._pid or self._opener != os.getpid():
            self.close()
            try:
                self._fd = os.pidfd_open(pid)
            except ProcessLookupError:
                return False
            except OSError:  # no pidfds in this kernel, or not permitted
                self._fallback = True
                return _pid_alive(pid)
            self._pid, self._opener = pid, os.getpid()
            self._poll = select.poll()
            self._poll.register(self._fd, select.POLLIN)
        return not self._poll.poll(0)

    def close(self) -> None:
        if self._fd >= 0:  # in a forked child, its own copy of the descriptor
            os.close(self._fd)
        self._fd, self._pid, self._poll = -1, 0, None


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except FileNotFoundError:
        return False
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    # the state letter follows the parenthesised command name
    state = stat[stat.rfind(b")") + 2 : stat.rfind(b")") + 3]
    return state not in (b"Z", b"X", b"x")


def _json_default(obj: object) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (Path, bytes)):
        return str(obj)
    if hasattr(obj, "value"):  # enums
        return obj.value
    return repr(obj)
