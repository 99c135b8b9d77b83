"""What the loop checks now and then rather than every tick: the log writer's health, the owner's
pid, and the events the backend and the supervisor collected."""

from __future__ import annotations

import os
from typing import Any

from hw.base import Backend
from labd.safety import FaultCode, SafetyMonitor
from logs.ring import TickRing

#: every this many ticks: the writer's failure flag and the owner's pid (cheap)
WATCH_TICKS = 32


class Housekeeping:
    """Every :data:`WATCH_TICKS` ticks the writer's flag and the owner; about 10 times a second whether
    the writer process is alive (a writer killed outright never sets its flag, and the ring would take
    seconds to overflow) and the backend's and the supervisor's events, onto ``/events``."""

    def __init__(
        self,
        rate_hz: float,
        safety: SafetyMonitor,
        ring: TickRing,
        backend: Backend,
        supervisor: Any,
        owner_pid: int | None,
    ) -> None:
        self.safety = safety
        self.ring = ring
        self.backend = backend
        self.supervisor = supervisor
        self.owner_pid = owner_pid
        self.every = max(1, round(0.1 * rate_hz))
        self.next_slow = self.every

    def run(self, k: int, t_s: float) -> tuple[int, int]:
        """The checks due at tick ``k``; returns (the next tick one is due, the tick's fault code).

        Call it at the tick it said, and only while no fault is latched."""
        safety, ring = self.safety, self.ring
        code = 0
        if not k % WATCH_TICKS:
            if ring.writer_failed:
                code = safety.latch(FaultCode.LOG, t_s, "the log writer failed (full disk?)")
            elif self.owner_pid is not None and os.getppid() != self.owner_pid:
                code = safety.latch(FaultCode.OWNER_DIED, t_s, f"the owner (pid {self.owner_pid}) died")
        if k >= self.next_slow and not code:
            self.next_slow = k + self.every
            if not ring.writer_alive():
                code = safety.latch(FaultCode.LOG, t_s, "the log writer process is gone")
            for kind, payload in self.backend.pop_events():
                ring.push_event(kind, payload)
            supervisor = self.supervisor
            if supervisor is not None and supervisor.events:
                for kind, payload in supervisor.pop_events():
                    ring.push_event(kind, payload)
        return min((k // WATCH_TICKS + 1) * WATCH_TICKS, self.next_slow), code
