"""The wheel's run-summary figures: the contact point's path error and the orientation errors (Chapter 4).

The XY path error is ‖(x, y) − (x_d, y_d)‖ (4.6)–(4.7) per tick, from the simulator's contact point
(4.2)–(4.3) when the log has it (``contact_x_m``), else from the law's odometry (``contact_x_hat_m``);
the orientation errors are q − q_d of ψ, θ, φ against the desired histories the law tracked. Ticks
where the law did not run (a fault) are left out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from logs.record import TickSchema

ANGLES = ("psi", "theta", "phi")


class WheelRunTracker:
    """Accumulates the figures tick by tick (the loop's ``rig.run_tracker``)."""

    def __init__(self, schema: TickSchema) -> None:
        idx = schema.index
        self.source = "simulator" if "contact_x_m" in schema.names else "odometry"
        stem = "contact_{}_m" if self.source == "simulator" else "contact_{}_hat_m"
        self._xy = (idx(stem.format("x")), idx(stem.format("y")))
        self._xy_d = (idx("contact_x_d_m"), idx("contact_y_d_m"))
        self._angles = [(idx(f"{a}_rad"), idx(f"{a}_d_rad")) for a in ANGLES]
        self._fault = idx("fault")
        self.n = 0
        self.sum_sq_xy = self.max_xy = self.end_xy = 0.0
        self.sum_sq = [0.0] * len(ANGLES)
        self.end = [0.0] * len(ANGLES)

    def add(self, row: Sequence[float]) -> None:
        if row[self._fault]:
            return
        (ix, iy), (jx, jy) = self._xy, self._xy_d
        err = math.hypot(row[ix] - row[jx], row[iy] - row[jy])
        self.n += 1
        self.sum_sq_xy += err * err
        self.max_xy = max(self.max_xy, err)
        self.end_xy = err
        for k, (i, j) in enumerate(self._angles):
            e = row[i] - row[j]
            self.sum_sq[k] += e * e
            self.end[k] = e

    def summary(self) -> dict[str, Any]:
        n = self.n
        out: dict[str, Any] = {
            "contact_xy_source": self.source,
            "xy_max_path_error_m": self.max_xy if n else None,
            "xy_rms_path_error_m": math.sqrt(self.sum_sq_xy / n) if n else None,
            "xy_end_path_error_m": self.end_xy if n else None,
        }
        for k, a in enumerate(ANGLES):
            out[f"{a}_end_error_rad"] = self.end[k] if n else None
            out[f"{a}_rms_error_rad"] = math.sqrt(self.sum_sq[k] / n) if n else None
        out["orientation_end_error_rad"] = max(abs(e) for e in self.end) if n else None
        return out
