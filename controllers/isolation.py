"""A plugin in a process of its own (``supervisor.isolation = "process"``), fed each tick through shared
memory and answered within a deadline inside the period.

The loop writes the tick's inputs and a request number into a few shared float64 words and wakes the
plugin's process with one byte on a pipe; it then waits for the answer's number to match, but never
past the deadline. A missing answer is :class:`~controllers.plugin.PluginLate` (the supervisor's
fallback tick); a process that is gone is :class:`~controllers.plugin.PluginDead` (the fallback for the
rest of the run). The plugin's process can hang, crash, leak or call ``os._exit``: the loop only ever
reads words it owns a copy of, and the safety layer below never depends on it.
"""

from __future__ import annotations

import math
import mmap
import os
import pickle
import select
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

from controllers.base import Controller, Desired
from controllers.plugin import PluginDead, PluginLate, RigInfo
from labd.core.errors import ConfigError, ControllerFault

# word indices (_OP: 0 a command, 1 a reset: the plugin rebuilt as new)
_REQ, _ANS, _STATUS, _READY, _T, _OP = 0, 1, 2, 3, 4, 5
_IN = 6
#: the deadline in simulated-clock runs: nothing is real-time there, so a run does not depend on load,
#: and a plugin that hangs still cannot hang the run
SIMULATED_DEADLINE_S = 1.0
#: seconds the plugin's process has to import and build the plugin
START_TIMEOUT_S = 60.0


def _layout(rig: RigInfo) -> tuple[int, int]:
    """(first answer word, total words) for the rig: t, q, q̇, the specified axes' (pos, rate, acc)."""
    n, s = rig.n, len(rig.specified)
    out = _IN + 2 * n + 3 * s
    return out, out + rig.m


class IsolatedLaw(Controller):
    """The plugin ``kind`` behind shared memory in a spawned process; ``deadline_s`` after each request."""

    def __init__(self, kind: str, rig: RigInfo, params: Any, deadline_s: float, name: str) -> None:
        self.kind = kind
        self.rig = rig
        self.params = params
        self.deadline_ns = int(deadline_s * 1e9)
        self.name = name
        self.t_s = 0.0
        self._proc: Any = None
        self._words: Any = None
        self._map: Any = None
        self._wake: Any = None
        self._seq = 0
        self._dead = False
        self._out, self._size = _layout(rig)
        self.round_trips_ns: list[int] = []  # each answered call's round trip (the bench reads these)

    # --- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the plugin's process and wait until it has built the plugin (ConfigError otherwise).

        A plain child process (``python -m controllers.isolation``), not a multiprocessing one: the
        loop may itself run in a daemonic process, which multiprocessing forbids to have children. The
        words are a memfd mapped by both; the wake is a pipe; both are handed over as descriptors."""
        if self._proc is not None:
            return
        mem = os.memfd_create(f"labd-plugin-{self.name}", os.MFD_CLOEXEC)
        os.ftruncate(mem, 8 * self._size)
        self._map = mmap.mmap(mem, 8 * self._size)
        self._words = memoryview(self._map).cast("d")
        r, w = os.pipe()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "controllers.isolation", str(mem), str(r), str(os.getpid())],
                stdin=subprocess.PIPE,
                pass_fds=(mem, r),
                env=env,
            )
        finally:
            os.close(mem)
            os.close(r)
        assert proc.stdin is not None
        with proc.stdin:
            pickle.dump((self.kind, self.rig, self.params, self._size), proc.stdin)
        self._proc, self._wake = proc, w
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._words[_READY]:
            if proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise ConfigError(f"controller.kind: plugin {self.name}'s process did not start")
            time.sleep(0.005)
        if self._words[_READY] < 0:
            self.close()
            raise ConfigError(f"controller.kind: plugin {self.name} could not be built in its process")
        self._dead = False

    def close(self) -> None:
        """Stop the plugin's process (safe to call twice)."""
        proc, self._proc = self._proc, None
        if self._wake is not None:
            os.close(self._wake)  # the process leaves when its wake pipe closes
            self._wake = None
        if proc is not None:
            try:
                proc.wait(0.5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        if self._words is not None:
            words, self._words = self._words, None
            try:
                words.release()
                self._map.close()
            except BufferError:
                pass  # a slice still alive: the mapping goes with the last reference

    def reset(self) -> None:
        """The plugin rebuilt as new in its process (a new process when it died or never started)."""
        self.t_s = 0.0
        self.round_trips_ns = []
        if self._proc is None:
            return  # built as new when it starts (the loop starts it before arming: start())
        if self._dead or self._proc.poll() is not None:
            self.close()
            self.start()
            return
        w = self._words
        self._seq += 1
        w[_OP] = 1.0
        w[_REQ] = float(self._seq)
        os.write(self._wake, b"\x01")
        deadline = time.monotonic() + START_TIMEOUT_S
        while w[_ANS] != self._seq:
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                self.start()
                return
            time.sleep(0.0005)
        w[_OP] = 0.0

    def simulated_clock(self) -> None:
        """A simulated-clock run: wait for answers up to SIMULATED_DEADLINE_S (deterministic under load)."""
        self.deadline_ns = int(SIMULATED_DEADLINE_S * 1e9)

    def set_time(self, t_s: float) -> None:
        self.t_s = t_s

    # --- per tick ----------------------------------------------------------------------------------
    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        if self._dead:
            raise PluginDead(f"{self.name}: its process is gone")
        if self._proc is None:
            self.start()
        w = self._words
        perf = time.perf_counter_ns
        t0 = perf()
        w[_T] = self.t_s
        i = _IN
        for v in q:
            w[i] = v
            i += 1
        for v in dq:
            w[i] = v
            i += 1
        for part in desired:
            for v in part:
                w[i] = v
                i += 1
        self._seq += 1
        seq = float(self._seq)
        w[_REQ] = seq
        try:
            os.write(self._wake, b"\x01")
        except OSError:
            self._dead = True
            raise PluginDead(f"{self.name}: its process is gone") from None
        give_up = t0 + self.deadline_ns
        while w[_ANS] != seq:
            if perf() > give_up:
                if self._proc.poll() is not None:
                    self._dead = True
                    raise PluginDead(f"{self.name}: its process is gone (exit code {self._proc.returncode})")
                raise PluginLate(f"{self.name}: no answer within {self.deadline_ns / 1000:.0f} µs")
        u = list(w[self._out : self._size])
        status = w[_STATUS]
        self.round_trips_ns.append(perf() - t0)
        if status:
            raise ControllerFault(f"{self.name}: raised, or answered with the wrong count, in its process")
        return u


def _serve(kind: str, rig: RigInfo, params: Any, words: Any, fd: int, owner: int) -> None:
    """The plugin's process: build it, then answer each request; leave when the owner is gone."""
    from controllers import registry

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the owner stops the run; this process follows
    try:
        if registry.is_file_spec(kind):
            kind = registry.load_file(kind)
        cls = registry.plugin_class(kind)
        p = cls.Params.model_validate(params) if cls.Params is not None else None
        command = cls(rig, p).command
    except Exception:
        words[_READY] = -1.0
        return
    n, s = rig.n, len(rig.specified)
    out, _ = _layout(rig)
    words[_READY] = 1.0
    done = 0.0
    followed = False
    while True:
        ready, _, _ = select.select([fd], [], [], 0.5)
        if not ready:
            if os.getppid() != owner:
                return
            continue
        if not os.read(fd, 4096):
            return  # the owner closed the pipe
        seq = words[_REQ]
        if seq == done:
            continue
        if words[_OP]:
            try:
                _warm(cls(rig, p).command, rig)  # first calls are slow (imports, caches): not on a tick
                command = cls(rig, p).command
                words[_STATUS] = 0.0
            except Exception:
                words[_STATUS] = 1.0
            words[_ANS] = done = seq
            followed = False
            continue
        if not followed:
            _follow(owner)  # the loop tunes itself just before its first tick: follow it each run
            followed = True
        while True:  # a consistent copy: the owner may post the next request meanwhile
            t_s = words[_T]
            vals = list(words[_IN:out])
            if words[_REQ] == seq:
                break
            seq = words[_REQ]
        q, dq = vals[:n], vals[n : 2 * n]
        k = 2 * n
        desired = (vals[k : k + s], vals[k + s : k + 2 * s], vals[k + 2 * s : k + 3 * s])
        try:
            u = [float(v) for v in command(t_s, q, dq, desired)]
            status = 0.0 if len(u) == rig.m else 1.0
        except Exception:
            u, status = [math.nan] * rig.m, 1.0
        for j in range(min(len(u), rig.m)):
            words[out + j] = u[j]
        words[_STATUS] = status
        words[_ANS] = seq
        done = seq


def _warm(command: Any, rig: RigInfo) -> None:
    """A few calls on a throwaway instance at rest (whatever they answer)."""
    n, s = rig.n, len(rig.specified)
    for _ in range(20):
        try:
            command(0.0, [0.0] * n, [0.0] * n, ([0.0] * s, [0.0] * s, [0.0] * s))
        except Exception:
            return


def _follow(owner: int) -> None:
    """Off the loop's CPU when it is pinned to one, and just below it when it runs SCHED_FIFO: woken, the
    plugin then runs at once on the other core instead of queueing behind every ordinary process."""
    try:
        mine = os.sched_getaffinity(owner)
        every = set(range(os.cpu_count() or 1))
        if len(mine) == 1 and len(every) > 1:
            os.sched_setaffinity(0, every - mine)
        if os.sched_getscheduler(owner) == os.SCHED_FIFO:
            prio = os.sched_getparam(owner).sched_priority
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, prio - 1)))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass  # not permitted here: the plugin answers as an ordinary process


def _main(argv: list[str]) -> None:
    """``python -m controllers.isolation MEMFD PIPEFD OWNER`` with (kind, rig, params, words) pickled on
    stdin by :meth:`IsolatedLaw.start` (its own parent: nothing else writes there)."""
    mem, fd, owner = (int(a) for a in argv)
    kind, rig, params, size = pickle.load(sys.stdin.buffer)
    words = memoryview(mmap.mmap(mem, 8 * size)).cast("d")
    _serve(kind, rig, params, words, fd, owner)


if __name__ == "__main__":
    _main(sys.argv[1:])
