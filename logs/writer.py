"""The MCAP log writer, parent side: start the writer process of one run and hold its handle.

``start_writer_process(path, ring_name, metadata=…, config=…, params=…)`` checks the path, starts
``python -m logs.writer_process`` (:mod:`logs.writer_process`, never on the loop's thread) and returns
once the file is open and its header, config and parameter set are on disk (so an unwritable path is a
:class:`LogError` before the run arms). :meth:`WriterHandle.finish` hands over the summary; the
writer drains the rest of the ring, writes the summary as metadata and closes the file.

What the writer does when the producer dies, the parent goes away or a write fails is described in
:mod:`logs.writer_process`; the parent sees it as a :class:`WriterResult` status or a :class:`LogError`.

Protocol with the child: one JSON line per message on the child's stdin (``start``, ``finish``,
``abort``) and stdout (``ready``, ``error``, ``done``).
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

from labd.core.errors import ConfigError, LogError
from logs.ring import TickRing

#: the child's module: ``python -m logs.writer_process``
WRITER_MODULE = "logs.writer_process"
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
    run_bytes = max(0, expected_ticks) * EST_BYTES_PER_TICK
    total = shutil.disk_usage(p.parent).total
    margin = f"{MIN_FREE_BYTES // 2**20} MiB"
    if run_bytes + MIN_FREE_BYTES > total:
        # the request itself is too long for this disk, however empty: a bad request, not a full disk
        raise ConfigError(
            f"duration_s: the run's log would need {run_bytes / 1e9:.3g} GB ({expected_ticks} ticks) plus a "
            f"{margin} margin, more than the log disk holds ({total / 1e9:.3g} GB): shorten the run or lower "
            "rate_hz"
        )
    need = MIN_FREE_BYTES + run_bytes
    if free < need:
        raise LogError(
            f"not enough disk space for the log {p}: {free / 1e6:.1f} MB free, {need / 1e6:.1f} MB needed "
            f"(the run's {run_bytes / 1e6:.1f} MB for {expected_ticks} ticks plus a {margin} margin; "
            "the disk is full or nearly so)"
        )
    return p


class ConfigData(Protocol):
    """A config that can give itself as plain data (the application's ``LabConfig``)."""

    def to_toml_dict(self) -> dict[str, Any]: ...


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
            self._proc.stdin.write(json.dumps(msg, default=json_default).encode() + b"\n")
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
            return _wait_exit(self._proc, timeout)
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


def _wait_exit(proc: subprocess.Popen[bytes], timeout: float | None) -> int | None:
    """``proc``'s exit status, or None after ``timeout`` s. Woken by the exit itself (a pidfd, Linux):
    ``Popen.wait(timeout)`` polls with sleeps growing to 50 ms, as long as a whole fast run's start
    takes for its last step, the writer's exit after its final answer."""
    if timeout is not None and proc.returncode is None and hasattr(os, "pidfd_open"):
        try:
            fd = os.pidfd_open(proc.pid)
        except OSError:  # reaped meanwhile, or no pidfd in this kernel: Popen's own wait
            pass
        else:
            try:
                ready, _, _ = select.select([fd], [], [], timeout)
            finally:
                os.close(fd)
            return proc.wait() if ready else None
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        return None


def spawn_writer() -> subprocess.Popen[bytes]:
    """A writer process, booting, not yet told its run: :func:`start_writer_process` (``spawned=``) sends
    it the run later. Its interpreter and imports then load on another CPU while the caller builds the
    run (a fast run's first tick comes that much sooner); :func:`discard_spawned` if the run is refused.
    """
    try:
        return subprocess.Popen(
            [sys.executable, "-m", WRITER_MODULE],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=_child_env(),
            close_fds=True,
            start_new_session=False,
        )
    except OSError as err:
        raise LogError(f"cannot start the log writer process: {err}") from err


def discard_spawned(proc: subprocess.Popen[bytes]) -> None:
    """A spawned writer whose run was refused: killed at once (told no run, it has opened no file; a
    refusal does not wait for its imports to finish) and reaped."""
    if proc.poll() is None:
        proc.kill()
    for pipe in (proc.stdin, proc.stdout):
        if pipe is not None:
            with contextlib.suppress(OSError):
                pipe.close()
    proc.wait()


def start_writer_process(
    path: str | Path,
    ring: TickRing | str,
    *,
    metadata: Mapping[str, Any],
    config: Mapping[str, Any] | ConfigData,
    params: Mapping[str, Any] | None = None,
    expected_ticks: int = 0,
    start_unix_ns: int | None = None,
    avoid_cpu: int | None = None,
    timeout: float = _START_TIMEOUT_S,
    spawned: subprocess.Popen[bytes] | None = None,
) -> WriterHandle:
    """Start the writer for one run; returns when the file is open and its header is written.

    ``ring``: the run's :class:`TickRing` (or its name); ``metadata``: run facts (run_id, kind,
    backend, rate_hz …; non-string values are stored as JSON) written as the ``labd`` metadata with the
    labd version; ``config``: the full resolved config (``labd.config.LabConfig`` or its plain data);
    ``params``: the parameter set in use (default: the config's ``rig.plant``); ``avoid_cpu``: the
    CPU the run's loop pins itself to, which the writer keeps off; ``spawned``: a process from
    :func:`spawn_writer` to use (the caller discards it if this raises first). Raises :class:`LogError`
    for an unwritable path or a full disk.
    """
    ring_name = ring.name if isinstance(ring, TickRing) else str(ring)
    config_data: dict[str, Any] = dict(config) if isinstance(config, Mapping) else config.to_toml_dict()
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
        "avoid_cpu": avoid_cpu,
    }
    proc = spawned if spawned is not None and spawned.poll() is None else spawn_writer()
    if spawned is not None and proc is not spawned:
        discard_spawned(spawned)
    handle = WriterHandle(proc, p, ring_name)
    try:
        handle._send(start)
        handle._wait_for("ready", timeout)
    except LogError:
        handle.kill()
        raise
    return handle


def _child_env() -> dict[str, str]:
    """The writer's environment: the parent's, plus the source tree only when labd is not installed.

    An installed labd (a wheel, or ``pip install -e``) is importable by ``sys.executable`` as it is;
    only an uninstalled checkout needs its root on the child's path.
    """
    env = dict(os.environ)
    try:
        metadata.distribution("labd")
    except metadata.PackageNotFoundError:
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _meta_str(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, default=json_default)


def json_default(obj: object) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "value"):
        return obj.value
    return str(obj)
