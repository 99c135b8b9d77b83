"""Anti-stiction: a friction feed-forward in volts keyed on the observer's velocity estimate (docs/thesis.md).

    V_ff = sign(v̂)·[F_c + (F_s − F_c)·exp(−(v̂/v_s)²)] / A4,    0 when |v̂| ≤ dead band,

with direction-dependent Coulomb (F_c) and breakaway (F_s) levels. While the cart sticks, v̂ builds
up from the controller's push (the frictionless observer expects motion), so the feed-forward breaks
the cart loose the way the controller wants. Keyed on the desired velocity or on the command's sign
instead, the DLA diverged in the study. The observer must then be driven by V − V_ff.
"""

from __future__ import annotations

import math

from controllers.config import AntistictionConfig


class FrictionFeedForward:
    """V_ff(v̂) in input units (volts, or newtons for a force-input plant with A4 = 1)."""

    def __init__(self, cfg: AntistictionConfig, a4_n_per_v: float) -> None:
        self.cfg = cfg
        self._inv_a4 = 1.0 / a4_n_per_v
        self._cp, self._cn = cfg.coulomb_pos_n, cfg.coulomb_neg_n
        self._sp, self._sn = cfg.static_pos_n, cfg.static_neg_n
        self._inv_vs = 1.0 / cfg.stribeck_velocity_mps
        self._band = cfg.deadband_mps

    def volts(self, velocity_estimate_mps: float) -> float:
        v = velocity_estimate_mps
        if abs(v) <= self._band:
            return 0.0
        r = v * self._inv_vs
        boost = math.exp(-r * r)
        if v > 0.0:
            return (self._cp + (self._sp - self._cp) * boost) * self._inv_a4
        return -(self._cn + (self._sn - self._cn) * boost) * self._inv_a4
