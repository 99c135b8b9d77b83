"""Conversion between raw quadrature counts and the rig's coordinates (SI units)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rigs.config import EncoderParams


@dataclass(frozen=True, slots=True)
class EncoderScale:
    """Counts ↔ (cart_position_m, pendulum_angle_rad), with the zero counts of the rig."""

    cart_counts_per_m: float
    pendulum_counts_per_rev: int
    cart_zero_counts: int = 0
    pendulum_zero_counts: int = 0

    @classmethod
    def from_config(cls, p: EncoderParams) -> EncoderScale:
        return cls(p.cart_counts_per_m, p.pendulum_counts_per_rev, p.cart_zero_counts, p.pendulum_zero_counts)

    @property
    def cart_m_per_count(self) -> float:
        return 1.0 / self.cart_counts_per_m

    @property
    def pendulum_rad_per_count(self) -> float:
        return 2.0 * math.pi / self.pendulum_counts_per_rev

    def cart_position_m(self, counts: int) -> float:
        return (counts - self.cart_zero_counts) / self.cart_counts_per_m

    def pendulum_angle_rad(self, counts: int) -> float:
        return (counts - self.pendulum_zero_counts) * (2.0 * math.pi / self.pendulum_counts_per_rev)


@dataclass(frozen=True, slots=True)
class SensorScale:
    """One linear sensor channel: value = (counts − zero)/counts_per_unit.

    An encoder counts without bound; an analog channel (``full_scale_counts`` set) is an ADC whose
    codes are clipped to 0 … full scale, so a value outside its range reads as the range's end.
    """

    counts_per_unit: float
    zero_counts: int = 0
    full_scale_counts: int | None = None

    def value(self, counts: int) -> float:
        return (counts - self.zero_counts) / self.counts_per_unit

    def counts(self, value: float, grid_offset: float = 0.0) -> int:
        """What the sensor reads for ``value`` (floor: a quadrature counter or ADC reports the last edge)."""
        c = self.zero_counts + math.floor(value * self.counts_per_unit + grid_offset)
        if self.full_scale_counts is not None:
            c = min(max(c, 0), self.full_scale_counts)
        return c
