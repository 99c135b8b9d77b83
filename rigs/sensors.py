"""One linear sensor channel of any rig: raw counts ↔ the axis's value (SI units)."""

from __future__ import annotations

import math
from dataclasses import dataclass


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
