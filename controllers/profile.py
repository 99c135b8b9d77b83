"""Open-loop commands: a voltage profile of linear segments (the system-identification runs).

The loop asks :meth:`VoltageProfile.volts_at` each tick instead of the control law; the identification
designs (:mod:`sysid.design`) build one, and :mod:`sysid.simdata` drives the simulator with it directly.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from labd.core.errors import ConfigError


@dataclass(frozen=True)
class VoltageProfile:
    """An open-loop command: segments of (duration_s, start_volts, end_volts), linear within each.

    A constant segment (start == end) is a step or a rest; a sloped one a ramp. After the last segment
    the command is 0 V.
    """

    segments: tuple[tuple[float, float, float], ...]

    def __post_init__(self) -> None:
        segs = tuple((float(d), float(a), float(b)) for d, a, b in self.segments)
        if not segs:
            raise ConfigError("voltage profile: no segments")
        for i, (d, a, b) in enumerate(segs):
            if not (math.isfinite(d) and d > 0):
                raise ConfigError(f"voltage profile segment {i}: duration {d!r} is not > 0 (seconds)")
            if not (math.isfinite(a) and math.isfinite(b)):
                raise ConfigError(f"voltage profile segment {i}: volts ({a!r}, {b!r}) are not finite")
        object.__setattr__(self, "segments", segs)
        ends: list[float] = []
        t = 0.0
        for d, _, _ in segs:
            t += d
            ends.append(t)
        object.__setattr__(self, "_ends", tuple(ends))

    @classmethod
    def from_segments(cls, segments: Sequence[Sequence[float]]) -> VoltageProfile:
        out: list[tuple[float, float, float]] = []
        for i, seg in enumerate(segments):
            if len(seg) != 3:
                raise ConfigError(
                    f"voltage profile segment {i}: {list(seg)!r} is not (duration_s, start_volts, end_volts)"
                )
            out.append((float(seg[0]), float(seg[1]), float(seg[2])))
        return cls(tuple(out))

    @property
    def duration_s(self) -> float:
        ends: tuple[float, ...] = object.__getattribute__(self, "_ends")
        return ends[-1]

    @property
    def max_abs_volts(self) -> float:
        return max(max(abs(a), abs(b)) for _, a, b in self.segments)

    def volts_at(self, t_s: float) -> float:
        """The command at ``t_s`` seconds after the run started (0 V before 0 and after the end)."""
        ends: tuple[float, ...] = object.__getattribute__(self, "_ends")
        if t_s < 0.0 or t_s >= ends[-1]:
            return 0.0
        i = bisect.bisect_right(ends, t_s)
        d, a, b = self.segments[i]
        t0 = ends[i] - d
        return a + (b - a) * ((t_s - t0) / d)

    def __getstate__(self) -> dict[str, Any]:
        return {"segments": self.segments}

    def __setstate__(self, state: dict[str, Any]) -> None:
        object.__setattr__(self, "segments", tuple(state["segments"]))
        self.__post_init__()
