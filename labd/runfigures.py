"""A run summary's figures beyond the loop's own: the largest |q| per axis and |u| per input, and the
figures a rig adds from every tick's row (the rolling wheel's path and orientation errors, Chapter 4).

Both are presentation, found by the rig's name here (a subclass inherits its parent's): a rig not
listed gets the defaults derived from its description — ``max_abs_<position field>`` per axis,
``max_abs_<input>`` per input, no tracker — so a rig package carries no summary code.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from labd.rigview import for_rig
from logs.record import TickSchema
from rigs.base import RigModel


class RunTracker(Protocol):
    """Handed every tick's row (``add``); its ``summary()`` joins the run summary."""

    def add(self, row: Sequence[float]) -> None: ...

    def summary(self) -> dict[str, Any]: ...


Maxima = Callable[[RigModel, Sequence[float] | None, Sequence[float]], dict[str, Any]]


def default_maxima(
    rig: RigModel, max_abs_q: Sequence[float] | None, max_abs_u: Sequence[float]
) -> dict[str, Any]:
    """The largest |q| per axis and |u| per input, named after their fields (None: no tick ran)."""
    out: dict[str, Any] = {}
    for i, a in enumerate(rig.axes):
        out[f"max_abs_{a.position_field}"] = max_abs_q[i] if max_abs_q is not None else None
    for j, u in enumerate(rig.inputs):
        out[f"max_abs_{u.name}"] = max_abs_u[j]
    return out


def _cart_maxima(
    rig: RigModel, max_abs_q: Sequence[float] | None, max_abs_u: Sequence[float]
) -> dict[str, Any]:
    """The cart's keys as every summary since the first has had them."""
    return {
        "max_abs_pendulum_rad": max_abs_q[1] if max_abs_q is not None else None,
        f"max_abs_{rig.inputs[0].name}": max_abs_u[0],
    }


ANGLES = ("psi", "theta", "phi")


class WheelRunTracker:
    """The rolling wheel's figures, tick by tick: the XY path error ‖(x, y) − (x_d, y_d)‖ (4.6)–(4.7)
    from the simulator's contact point (4.2)–(4.3) when the log has it (``contact_x_m``), else from the
    law's odometry (``contact_x_hat_m``), and the orientation errors q − q_d of ψ, θ, φ against the
    desired histories the law tracked. Ticks where the law did not run (a fault) are left out."""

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


#: a rig's own maxima keys, by rig name (the default: :func:`default_maxima`)
MAXIMA: dict[str, Maxima] = {"lab-cart": _cart_maxima}
#: a rig's own run figures, by rig name: built from the run's tick schema (the default: none)
TRACKERS: dict[str, Callable[[TickSchema], RunTracker]] = {"rolling-wheel": WheelRunTracker}


def summary_maxima(
    rig: RigModel, max_abs_q: Sequence[float] | None, max_abs_u: Sequence[float]
) -> dict[str, Any]:
    """The run summary's maxima for ``rig`` (``max_abs_q`` None: no tick ran)."""
    return (for_rig(MAXIMA, rig) or default_maxima)(rig, max_abs_q, max_abs_u)


def run_tracker(rig: RigModel, schema: TickSchema) -> RunTracker | None:
    """``rig``'s run figures for a run logged in ``schema``, or None."""
    make = for_rig(TRACKERS, rig)
    return make(schema) if make is not None else None
