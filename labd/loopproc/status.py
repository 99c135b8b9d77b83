"""What the owner can say about the loop process at any moment: :class:`LoopStatus`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from labd.runs import RunState


@dataclass(frozen=True)
class LoopStatus:
    """A snapshot of the loop process and its backend, for ``GET /rig`` and ``labd status``."""

    backend: str
    lifecycle: str  # "stopped" | "starting" | "ready" | "running" | "dead" | "closed"
    armed: bool
    run_id: str | None
    run_state: RunState
    faults: list[dict[str, Any]]
    sample: dict[str, float] | None  # latest tick, SI units
    ticks: int
    lateness: dict[str, Any]
    pid: int | None
    alive: bool

    def as_dict(self) -> dict[str, Any]:
        return {
            "backend": self.backend,
            "lifecycle": self.lifecycle,
            "armed": self.armed,
            "run_id": self.run_id,
            "run_state": self.run_state.value,
            "faults": list(self.faults),
            "sample": self.sample,
            "ticks": self.ticks,
            "lateness": self.lateness,
            "pid": self.pid,
            "alive": self.alive,
        }


def histogram_quantile(hist: list[tuple[float, int]], q: float) -> float | None:
    """The q-quantile (µs) of a bucketed histogram, interpolated within the bucket (as Prometheus)."""
    total = sum(c for _, c in hist)
    if total == 0:
        return None
    rank = q * total
    lo = 0.0
    seen = 0
    for bound, count in hist:
        if seen + count >= rank and count:
            if math.isinf(bound):
                return lo
            return lo + (bound - lo) * (rank - seen) / count
        seen += count
        lo = bound if not math.isinf(bound) else lo
    return lo
