"""The wheel's contact point in the control chain: odometry (4.2)–(4.3), the desired point (4.6)–(4.7),
and the optional navigator that re-plans φ_d so the wheel returns to the figure eight.

Chapter 4's laws track the angles ψ, θ, φ; (4.2)–(4.3) leave x, y open loop, so after a push the
orientation recovers but the contact point stays offset (the thesis's closing remark, its future work).
The navigator closes that loop on the heading:

    e⊥ = −sin φ_p (x_d − x̂) + cos φ_p (y_d − ŷ)        cross-track error, left of the path > 0
    δ* = clip(atan(k e⊥ / v_d), ±δ_max)                  heading correction (ė⊥ ≈ −v sin δ ≈ −k e⊥)
    δ̈ = ω_f² (δ* − δ) − 2 ω_f δ̇                         critically damped: δ, δ̇, δ̈ are consistent
    φ_d ← φ_p + δ,  φ̇_d ← φ̇_p + δ̇,  φ̈_d ← φ̈_p + δ̈

with φ_p the path's heading (4.4) and v_d = R ψ̇_d. (x̂, ŷ) is dead reckoning from the state the law
sees (trapezoidal (4.2)–(4.3) from the path's start), so it works on a real wheel as on the simulator,
and a replay recomputes it bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from controllers.base import ControlLayout, Controller, Desired
from labd.core.section import Section, q
from rigs.rolling_wheel.path import FigureEightPath

#: the fields :class:`ContactPointGuidance` adds to the control block (RollingWheelRig.extra_fields)
GUIDANCE_FIELDS = (
    "contact_x_hat_m",  # odometry (4.2)–(4.3) from the state the law sees
    "contact_y_hat_m",
    "contact_x_d_m",  # the path (4.6)–(4.7)
    "contact_y_d_m",
    "heading_correction_rad",  # δ the navigator adds to φ_d (0 without it)
)


class NavigatorParams(Section):
    """``[rig.plant.navigator]``: re-plan φ_d from the contact point (beyond the thesis; off by default)."""

    enabled: bool = q(False, "bool: steer the heading back onto the figure eight after a disturbance")
    gain_per_s: float = q(1.0, "1/s: k, the rate the cross-track error decays at", gt=0, le=100)
    max_correction_rad: float = q(0.3, "rad: δ_max, the largest heading change asked", gt=0, le=1.5)
    filter_radps: float = q(5.0, "rad/s: ω_f of the critically damped filter on δ", gt=0, le=1000)


class ContactPointGuidance(Controller):
    """Wraps the wheel's law: logs the contact point and its desired value, optionally re-plans φ_d."""

    def __init__(
        self,
        law: Controller,
        path: FigureEightPath,
        wheel_path: Any,
        layout: ControlLayout,
        specified: Sequence[str],
        navigator: NavigatorParams,
        phi_axis: int = 2,
    ) -> None:
        self.law = law
        self.name = law.name
        self.record = law.record
        self.path = path
        self.wheel_path = wheel_path  # the pipeline's trajectory: it keeps the time of its last sample
        self.navigator = navigator
        self._radius = path.wheel_radius_m
        self._j_phi = list(specified).index("phi")
        i = phi_axis
        self._i_phi = (layout.desired[i], layout.desired_rate[i], layout.desired_acceleration[i])
        self._extra = layout.extra
        self.reset()

    def unrecorded(self) -> Controller:
        self.law.unrecorded()
        self.record = ()
        return self

    def reset(self) -> None:
        self.law.reset()
        self._x, self._y = self.path.xy(0.0)
        self._prev_v: tuple[float, float] | None = None
        self._prev_t = 0.0
        self._delta = self._ddelta = 0.0

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        t_s = self.wheel_path.last_t_s
        # odometry: ẋ = R cos φ ψ̇, ẏ = R sin φ ψ̇ (4.2)–(4.3), trapezoidal between the law's ticks
        speed = self._radius * dq[0]
        v = (speed * math.cos(q[2]), speed * math.sin(q[2]))
        if self._prev_v is not None:
            h = 0.5 * (t_s - self._prev_t)
            self._x += h * (self._prev_v[0] + v[0])
            self._y += h * (self._prev_v[1] + v[1])
        self._prev_v, self._prev_t = v, t_s
        x_d, y_d = self.path.xy(t_s)
        nav = self.navigator
        if nav.enabled:
            desired = self._replan(desired, x_d, y_d, period_s)
        j = self._j_phi
        i_pos, i_vel, i_acc = self._i_phi
        record[i_pos], record[i_vel], record[i_acc] = desired[0][j], desired[1][j], desired[2][j]
        e = self._extra
        record[e[0]], record[e[1]], record[e[2]], record[e[3]] = self._x, self._y, x_d, y_d
        record[e[4]] = self._delta
        return self.law.update(q, dq, desired, period_s, record)

    def _replan(self, desired: Desired, x_d: float, y_d: float, period_s: float) -> Desired:
        nav = self.navigator
        pos, vel, acc = (list(v) for v in desired)
        j = self._j_phi
        phi_p = pos[j]
        cross = -math.sin(phi_p) * (x_d - self._x) + math.cos(phi_p) * (y_d - self._y)
        v_d = max(self._radius * abs(vel[0]), 1e-6)  # ψ̇_d is the first specified rate
        target = math.atan(nav.gain_per_s * cross / v_d)
        target = max(-nav.max_correction_rad, min(nav.max_correction_rad, target))
        w = nav.filter_radps
        dd = w * w * (target - self._delta) - 2.0 * w * self._ddelta
        self._ddelta += period_s * dd  # semi-implicit Euler: stable for ω_f·T < 2
        self._delta += period_s * self._ddelta
        pos[j] = phi_p + self._delta
        vel[j] += self._ddelta
        acc[j] += dd
        return pos, vel, acc
