"""The carts' two encoders: raw quadrature counts ↔ (cart position m, pendulum angle rad)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rigs.cart.config import EncoderParams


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
