"""A plugin in a process of its own (``supervisor.isolation = "process"``), fed each tick through shared
memory and answered within a deadline inside the period.

The loop writes the tick's inputs, its clock and a request number into a few shared float64 words and
wakes the plugin's process with one byte on a pipe; it then waits for the answer's number to match, but
never past the deadline. A missing answer is :class:`~controllers.plugin.PluginLate` (the supervisor's
fallback tick); a process that is gone is :class:`~controllers.plugin.PluginDead` (the fallback for the
rest of the run). The plugin's process can hang, crash, leak or call ``os._exit``: the loop only ever
reads words it owns a copy of, and the safety layer below never depends on it. A leak ends at the
process's address-space limit (``RLIMIT_AS``, set once the plugin is built): the allocation that
crosses it fails, and the process leaves at once, so the loop finds it gone.

A woken process answers late now and then on a shared VM (its CPU is handed over after a wake-up
latency that has a long tail), so in a real-time run (:meth:`IsolatedLaw.follow_loop`, before arming)
the plugin's process is put beside the loop, warmed, and from then on blocks only until ``spin_us``
before the next request is due (one period after the last), then watches the request word itself
until that long after, and blocks again if none came. Its garbage is collected after it answers, never
while it computes.
"""

from __future__ import annotations

import contextlib
import gc
import math
import mmap
import os
import pickle
import resource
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

# word indices (_OP: 0 a command, 1 a reset: the plugin rebuilt as new; _WARM: the number of the last
# warm-up request, answered by a spare instance (a number, not a mode, so that a warm-up answered late
# cannot be taken for a tick); _SENT: the loop's perf_counter_ns at the request; _SPIN: ns the plugin
# spins around the next request's due time, 0 while the loop is not tuned)
_REQ, _ANS, _STATUS, _READY, _T, _OP, _SENT, _SPIN, _WARM = 0, 1, 2, 3, 4, 5, 6, 7, 8
_IN = 9
#: the deadline in simulated-clock runs: nothing is real-time there, so a run does not depend on load,
#: and a plugin that hangs still cannot hang the run
SIMULATED_DEADLINE_S = 1.0
#: seconds the plugin's process has to import and build the plugin
START_TIMEOUT_S = 60.0
#: the exit code of a plugin's process that reached its memory limit
EXIT_MEMORY = 70
#: warm-up round trips before the rig is armed, one period apart (spare instance, answers unused)
WARM_CALLS = 20
#: seconds the warm-up may take in all (a slow plugin is warm sooner; a stuck one is left to the ticks)
WARM_BUDGET_S = 0.25
#: seconds without an answer after which a real-time plugin's process runs at ordinary priority until it
#: answers again: one stuck in a loop that never yields cannot then hold the other CPU against the log
#: writer, the daemon and the system (the fallback drives meanwhile)
DEMOTE_AFTER_S = 0.010
#: seconds the plugin's process blocks at most before it checks that its owner is still there
IDLE_S = 0.5


def _layout(rig: RigInfo) -> tuple[int, int]:
    """(first answer word, total words) for the rig: t, q, q̇, the specified axes' (pos, rate, acc)."""
    n, s = rig.n, len(rig.specified)
    out = _IN + 2 * n + 3 * s
    return out, out + rig.m


class IsolatedLaw(Controller):
    """The plugin ``kind`` behind shared memory in a spawned process; ``deadline_s`` after each request."""

    def __init__(
        self,
        kind: str,
        rig: RigInfo,
        params: Any,
        deadline_s: float,
        name: str,
        memory_limit_mb: float,
        spin_us: float = 0.0,
    ) -> None:
        self.kind = kind
        self.spin_ns = float(round(spin_us * 1000))
        self.memory_limit_bytes = int(memory_limit_mb * 1e6)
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
        self._realtime = False  # follow_loop put the process at SCHED_FIFO
        self._late_since = 0  # perf_counter_ns of the first request of the current late streak; 0: none
        self._demoted = False
        #: ("plugin", payload) events, taken in place by the supervisor (a list that is never replaced)
        self.notes: list[tuple[str, dict[str, Any]]] = []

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
            pickle.dump((self.kind, self.rig, self.params, self._size, self.memory_limit_bytes), proc.stdin)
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

    def follow_loop(self) -> None:
        """Once the loop's process is tuned, before the rig is armed: the plugin's process off the loop's
        CPU (when it is pinned to one) and two SCHED_FIFO steps below it (when it runs so), where
        permitted; then :data:`WARM_CALLS` round trips on a spare instance one period apart, so that
        the run's first answers are not its warm-up; then it spins ``spin_us`` around each request."""
        if self._proc is None or self._dead or self._proc.poll() is not None:
            return
        self._realtime = _place(self._proc.pid)
        self._late_since, self._demoted = 0, False
        w, perf = self._words, time.perf_counter_ns
        w[_SPIN] = self.spin_ns
        period_ns = int(self.rig.period_s * 1e9)
        give_up = perf() + int(WARM_BUDGET_S * 1e9)
        try:
            for _ in range(WARM_CALLS):
                t0 = perf()
                self._seq += 1
                w[_SENT] = float(t0)
                w[_WARM] = float(self._seq)
                w[_REQ] = float(self._seq)
                os.write(self._wake, b"\x01")
                while w[_ANS] != self._seq:
                    if perf() > give_up:
                        return  # slow, stuck or gone: the run's ticks find out (late or dead ticks)
                    time.sleep(0.0001)
                time.sleep(max(0.0, (t0 + period_ns - perf()) * 1e-9))
        except OSError:
            return  # gone: the first tick finds it so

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
        w[_SENT] = float(t0)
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
                    code = self._proc.returncode
                    why = "its memory limit" if code == EXIT_MEMORY else f"exit code {code}"
                    raise PluginDead(f"{self.name}: its process is gone ({why})")
                if self._realtime:
                    self._overdue(t0)
                raise PluginLate(f"{self.name}: no answer within {self.deadline_ns / 1000:.0f} µs")
        if self._late_since:
            self._answered_again()
        u = list(w[self._out : self._size])
        status = w[_STATUS]
        self.round_trips_ns.append(perf() - t0)
        if status:
            raise ControllerFault(f"{self.name}: raised, or answered with the wrong count, in its process")
        return u

    def _overdue(self, t0: int) -> None:
        """A late answer to the request sent at ``t0``: after DEMOTE_AFTER_S of them in a row, the
        process drops to ordinary priority (once; it keeps its CPUs)."""
        if not self._late_since:
            self._late_since = t0
        elif not self._demoted and t0 - self._late_since >= DEMOTE_AFTER_S * 1e9:
            self._demoted = True
            with contextlib.suppress(OSError):
                os.sched_setscheduler(self._proc.pid, os.SCHED_OTHER, os.sched_param(0))
            waited_ms = (t0 - self._late_since) * 1e-6
            self.notes.append(("plugin", {"t_s": self.t_s, "priority": "ordinary",
                                          "why": f"no answer for {waited_ms:.1f} ms"}))  # fmt: skip

    def _answered_again(self) -> None:
        """An answer in time after a late streak: back to the priority follow_loop gave it."""
        self._late_since = 0
        if self._demoted:
            self._demoted = False
            self._realtime = _place(self._proc.pid)
            self.notes.append(("plugin", {"t_s": self.t_s, "priority": "real-time", "why": "answers again"}))


def _serve(kind: str, rig: RigInfo, params: Any, words: Any, fd: int, owner: int, limit: int) -> None:
    """The plugin's process: build it, limit its memory, then answer each request; leave when the owner
    is gone or at the memory limit."""
    from controllers import registry

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the owner stops the run; this process follows
    try:
        if registry.is_file_spec(kind):
            kind = registry.load_file(kind)
        cls = registry.plugin_class(kind)
        p = cls.Params.model_validate(params) if cls.Params is not None else None
        command = spare = cls(rig, p).command
    except Exception:
        words[_READY] = -1.0
        return
    n, s = rig.n, len(rig.specified)
    out, _ = _layout(rig)
    period_ns = int(rig.period_s * 1e9)
    _limit_memory(limit)
    _quiet_gc()
    words[_READY] = 1.0
    done = 0.0
    while True:
        if not _wait(words, fd, done, owner, period_ns):
            return
        seq = words[_REQ]
        if words[_OP]:
            try:
                _warm(cls(rig, p).command, rig)  # first calls are slow (imports, caches): not on a tick
                command = cls(rig, p).command
                spare = cls(rig, p).command
                words[_STATUS] = 0.0
            except MemoryError:
                os._exit(EXIT_MEMORY)
            except Exception:
                words[_STATUS] = 1.0
            _quiet_gc()
            words[_ANS] = done = seq
            continue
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
            law = spare if words[_WARM] == seq else command
            u = [float(v) for v in law(t_s, q, dq, desired)]
            status = 0.0 if len(u) == rig.m else 1.0
        except MemoryError:
            os._exit(EXIT_MEMORY)  # at the limit: gone, so the loop's fallback drives from now on
        except Exception:
            u, status = [math.nan] * rig.m, 1.0
        for j in range(min(len(u), rig.m)):
            words[out + j] = u[j]
        words[_STATUS] = status
        words[_ANS] = seq
        done = seq
        _collect_young()  # answered: the next request is a period away


def _wait(words: Any, fd: int, done: float, owner: int, period_ns: int) -> bool:
    """Until a request other than ``done`` is posted (True), or the owner is gone (False).

    Blocked on the wake pipe, but with ``words[_SPIN]`` set only until that long before the next request
    is due (one period after the last), then watching the request word until that long after it: a
    request posted meanwhile is seen at once instead of after a wake-up; one that comes later still
    wakes the pipe. A wake byte whose request was already seen is read and passed over."""
    perf = time.perf_counter_ns
    while words[_REQ] == done:
        spin = words[_SPIN]
        idle = True
        timeout = IDLE_S
        if spin > 0.0:
            due = words[_SENT] + period_ns
            now = perf()
            if now < due - spin:
                timeout, idle = (due - spin - now) * 1e-9, False
            elif now < due + spin:
                end = due + spin
                while words[_REQ] == done and perf() < end:
                    pass
                if words[_REQ] != done:
                    return True
        ready, _, _ = select.select([fd], [], [], timeout)
        if ready:
            if not os.read(fd, 4096):
                return False  # the owner closed the pipe
        elif idle and os.getppid() != owner:
            return False
    return True


def _quiet_gc() -> None:
    """What the plugin built so far out of the collector's way (frozen), automatic collection off: a
    collection would otherwise start inside whichever call crosses its threshold."""
    gc.collect()
    gc.freeze()
    gc.disable()


def _collect_young() -> None:
    """The collection the automatic one would have made by now, after an answer instead of during one."""
    counts, thresholds = gc.get_count(), gc.get_threshold()
    if counts[0] >= thresholds[0]:
        older = counts[1] >= thresholds[1]
        gc.collect((2 if counts[2] >= thresholds[2] else 1) if older else 0)


def _limit_memory(extra_bytes: int) -> None:
    """RLIMIT_AS at what the process maps now plus ``extra_bytes`` (soft and hard: it cannot lift it)."""
    with open("/proc/self/statm", "rb") as f:
        mapped = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    resource.setrlimit(resource.RLIMIT_AS, (mapped + extra_bytes, mapped + extra_bytes))


def _warm(command: Any, rig: RigInfo) -> None:
    """A few calls on a throwaway instance at rest (whatever they answer)."""
    n, s = rig.n, len(rig.specified)
    for _ in range(20):
        try:
            command(0.0, [0.0] * n, [0.0] * n, ([0.0] * s, [0.0] * s, [0.0] * s))
        except Exception:
            return


def _place(pid: int) -> bool:
    """The plugin's process ``pid`` off this (the loop's) CPU when it is pinned to one, and two SCHED_FIFO
    steps below it when it runs so: woken, the plugin then runs at once on the other core instead of
    queueing behind every ordinary process, and a plugin that never yields still yields to the DAQ
    emulator, one step below the loop (labd.loop.pacing.tune_daq_emulator), which stands in for a board
    with a processor of its own. Set from here, so it does not wait for the plugin's own next turn."""
    try:
        mine = os.sched_getaffinity(0)
        others = os.sched_getaffinity(pid) - mine
        if len(mine) == 1 and others:
            os.sched_setaffinity(pid, others)
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            prio = os.sched_getparam(0).sched_priority
            os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(max(1, prio - 2)))
            return True
        os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass  # not permitted here: the plugin answers as an ordinary process
    return False


def _main(argv: list[str]) -> None:
    """``python -m controllers.isolation MEMFD PIPEFD OWNER`` with (kind, rig, params, words) pickled on
    stdin by :meth:`IsolatedLaw.start` (its own parent: nothing else writes there)."""
    mem, fd, owner = (int(a) for a in argv)
    kind, rig, params, size, limit = pickle.load(sys.stdin.buffer)
    words = memoryview(mmap.mmap(mem, 8 * size)).cast("d")
    _serve(kind, rig, params, words, fd, owner, limit)


if __name__ == "__main__":
    _main(sys.argv[1:])
