"""Integral action on the specified axes, around any tracking law (the DLA's option, docs/tuning.md).

z_I integrates the specified axes' error q − q_d; the law is handed the reference shifted by the
clamped integral, q_d − k_I·z_I, and its rate q̇_d − k_I·ż_I, so a constant bias (friction left over
by the compensator, the encoders' quantisation grid) is worked off instead of held as a steady error.
Anti-windup: z_I stops while the last command saturated, and never leaves |k_I·z_I| ≤ the clamp.
While an axis's reference stands still (rate and acceleration 0) z_I integrates at ``rest_fraction``
of its rate: at full rate it hunts on stiction and the encoders' counts there (the resting limit
cycle), held still it would keep what a move's lag put into it as a steady error (docs/tuning.md).

The wrapped law sees nothing but a different reference; the record keeps the true q_d (tracking error
is measured against it) and gets z_I in the control block's extra fields.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from controllers.base import ControlLayout, Controller, Desired


class IntegralAction(Controller):
    """``law`` with integral action on the specified axes (``k_i`` in 1/s, ``clamp`` in axis units)."""

    def __init__(
        self,
        law: Controller,
        *,
        layout: ControlLayout,
        specified: Sequence[int],
        gain_per_s: float,
        clamp: float,
        saturation: float,
        slots: Sequence[int],
        rest_fraction: float = 1.0,
    ) -> None:
        if not gain_per_s > 0 or not clamp > 0:
            raise ValueError(f"integral action needs k_I > 0 and a clamp > 0, got {gain_per_s}, {clamp}")
        self.law = law
        self.name = law.name
        self.record = law.record
        self.layout = layout
        self.specified = tuple(specified)
        self.k_i = float(gain_per_s)
        self.z_max = float(clamp) / self.k_i  # |z_I| bound: the clamp on the shift k_I·z_I
        self.saturation = float(saturation)
        self.rest_fraction = float(rest_fraction)
        self.slots = tuple(slots)
        if len(self.slots) != len(self.specified):
            raise ValueError(f"integral action needs one record slot per specified axis, got {self.slots}")
        self._one: tuple[int, int, int, int] | None = None  # one specified axis: its indices
        if len(self.specified) == 1:
            i0 = self.specified[0]
            self._one = (i0, layout.desired[i0], layout.desired_rate[i0], self.slots[0])
        self.reset()

    @classmethod
    def from_dla(
        cls,
        law: Controller,
        dla: Any,
        *,
        layout: ControlLayout,
        specified: Sequence[int],
        saturation: float,
        slots: Sequence[int],
        rest_fraction: float | None = None,
    ) -> IntegralAction:
        """From the ``[controller.dla]`` block's ``integral_gain_per_s``, ``integral_clamp_m`` and
        ``integral_rest_fraction`` (``rest_fraction`` given: that instead)."""
        at_rest = dla.integral_rest_fraction if rest_fraction is None else rest_fraction
        return cls(
            law, layout=layout, specified=specified, gain_per_s=dla.integral_gain_per_s,
            clamp=dla.integral_clamp_m, saturation=saturation, slots=slots, rest_fraction=at_rest,
        )  # fmt: skip

    def reset(self) -> None:
        self.law.reset()
        self.z = [0.0] * len(self.specified)
        self.held = False  # the last command saturated: integration paused

    # the linearisation (controllers.linear_tuning) moves the state directly
    def state(self) -> list[float]:
        return list(self.z)

    def set_state(self, z: Sequence[float]) -> None:
        self.z = [float(v) for v in z]

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        if self._one is not None:
            return self._update_one(q, dq, desired, period_s, record, *self._one)
        pos, vel, acc = desired
        k_i, z_max, at_rest = self.k_i, self.z_max, self.rest_fraction
        shifted_pos: list[float] = []
        shifted_vel: list[float] = []
        rates: list[float] = []
        for j, i in enumerate(self.specified):
            z = self.z[j]
            err = q[i] - pos[j]
            # anti-windup: no integration while saturated or where it would push z_I past the clamp
            pinned = (z >= z_max and err > 0.0) or (z <= -z_max and err < 0.0)
            rate = 0.0 if self.held or pinned else err
            if at_rest != 1.0 and vel[j] == 0.0 and acc[j] == 0.0:  # the reference stands still
                rate *= at_rest
            rates.append(rate)
            shifted_pos.append(pos[j] - k_i * z)
            shifted_vel.append(vel[j] - k_i * rate)
        out = self.law.update(q, dq, (shifted_pos, shifted_vel, acc), period_s, record)
        lay = self.layout
        for j, i in enumerate(self.specified):
            # the record keeps the true reference (the law may have written the shifted one)
            record[lay.desired[i]] = pos[j]
            record[lay.desired_rate[i]] = vel[j]
            record[self.slots[j]] = self.z[j]
            z = self.z[j] + period_s * rates[j]
            self.z[j] = min(max(z, -z_max), z_max)  # np.clip's value, without its ~3 µs per scalar call
        self.held = any(abs(v) >= self.saturation for v in out)
        return out

    def _update_one(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float],
        i: int, i_desired: int, i_rate: int, i_slot: int,
    ) -> list[float]:  # fmt: skip
        """:meth:`update` with one specified axis (the carts, the ball and beam): the same operations on
        scalars, without the per-axis lists (about a microsecond of a tick)."""
        pos, vel, acc = desired
        z_max, z, p0, v0 = self.z_max, self.z[0], pos[0], vel[0]
        err = q[i] - p0
        pinned = (z >= z_max and err > 0.0) or (z <= -z_max and err < 0.0)
        rate = 0.0 if self.held or pinned else err
        at_rest = self.rest_fraction
        if at_rest != 1.0 and v0 == 0.0 and acc[0] == 0.0:
            rate *= at_rest
        k_i = self.k_i
        out = self.law.update(q, dq, ([p0 - k_i * z], [v0 - k_i * rate], acc), period_s, record)
        record[i_desired] = p0
        record[i_rate] = v0
        record[i_slot] = z
        z_next = z + period_s * rate
        self.z[0] = min(max(z_next, -z_max), z_max)
        sat = self.saturation
        self.held = any(abs(v) >= sat for v in out)
        return out


def integral_fields(axis_fields: Sequence[tuple[str, str]]) -> tuple[str, ...]:
    """The tick-log names of z_I for (axis name, position unit) pairs: ``x_integral_ms`` (m·s)."""
    return tuple(f"{name}_integral_{unit}s" for name, unit in axis_fields)
