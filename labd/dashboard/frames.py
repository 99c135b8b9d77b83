"""The ``/live`` sample: the scope's fields of the newest tick of the active run (and the supervisor's
mode, reason and ratio when the run's controller is supervised).

Read from the run's tick ring (every field of the record is there, ‖s‖ and the bound included); before
the ring has a tick, or when it cannot be mapped, from the loop's live words (t, x, x_d, θ, θ_d, volts).
"""

from __future__ import annotations

import math
from typing import Any

from labd.api.daemon import Daemon
from labd.core.errors import LabError
from labd.dashboard.scope import live_fields
from labd.dashboard.tap import RunTap


class LiveFrames:
    """One per stream: it maps the ring itself and unmaps it on :meth:`close`."""

    def __init__(self, daemon: Daemon, controller: str | None = None) -> None:
        self.fields = live_fields(daemon.config, controller)
        self._daemon = daemon
        self._tap = RunTap(self._active_ring)

    def _active_ring(self) -> tuple[str, str] | None:
        try:
            return self._daemon.rig.active_ring()
        except LabError:  # the rig is closed (the daemon is stopping)
            return None

    def latest(self) -> dict[str, Any] | None:
        """``{"t_s": …, field: value, …}`` of the newest tick; None when no run is active."""
        records = self._tap.latest(1)
        if records is None or len(records) == 0:
            # the ring is not (or no longer) mapped: the live words, where they carry every field shown
            # (they hold positions, rates and commands, not the law's terms: a sample is all or nothing)
            words = self._daemon.live()
            t_s = words.get("t_s") if words is not None else None
            if words is None or not (isinstance(t_s, float) and math.isfinite(t_s)):
                return None  # no tick yet
            return words if all(f in words for f in self.fields) else None
        tick = records[-1]
        names = tick.dtype.names or ()
        frame: dict[str, Any] = {"t_s": int(tick["t_ns"]) * 1e-9}
        frame.update({f: float(tick[f]) for f in self.fields if f in names})
        return frame

    def close(self) -> None:
        self._tap.close()
