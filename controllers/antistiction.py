"""Anti-stiction: a friction feed-forward in volts keyed on the observer's velocity estimate (docs/thesis.md).

    V_ff = sign(v̂)·[F_c + (F_s − F_c)·exp(−(v̂/v_s)²)] / A4,    0 when |v̂| ≤ dead band,

with direction-dependent Coulomb (F_c) and breakaway (F_s) levels. While the cart sticks, v̂ builds
up from the controller's push (the frictionless observer expects motion), so the feed-forward breaks
the cart loose the way the controller wants. Keyed on the desired velocity or on the command's sign
instead, the DLA diverged in the study. The observer must then be driven by V − V_ff.

At standstill (|v̂| ≤ dead band) the feed-forward is 0 unless ``standstill_knee_v`` is set; then it is

    V_ff = F_s(sign u)·clip(u / knee, −1, 1) / A4,    u the command without V_ff,

so a small push the law makes at rest moves the cart at once instead of waiting for v̂ to build up,
while the pendulum leans further (the resting limit cycle, docs/tuning.md). It is a ramp, not the
command's sign: a sign would chatter ±F_s on the command's noise.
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
        self._inv_knee = 1.0 / cfg.standstill_knee_v if cfg.standstill_knee_v > 0 else 0.0

    def volts(self, velocity_estimate_mps: float, command: float = 0.0) -> float:
        """V_ff at v̂; ``command`` (input units, without V_ff) sets it at standstill."""
        v = velocity_estimate_mps
        if abs(v) <= self._band:
            r = command * self._inv_knee
            if r > 0.0:
                return min(r, 1.0) * self._sp * self._inv_a4
            if r < 0.0:
                return max(r, -1.0) * self._sn * self._inv_a4
            return 0.0
        r = v * self._inv_vs
        boost = math.exp(-r * r)
        if v > 0.0:
            return (self._cp + (self._sp - self._cp) * boost) * self._inv_a4
        return -(self._cn + (self._sn - self._cn) * boost) * self._inv_a4
