"""Test designs as data: the step series and the friction ramps, validated before anything moves.

Each design turns into one open-loop :class:`controllers.profile.VoltageProfile` (one logged run): a
lead-in at 0 V, then each step (or ramp) followed by a rest at 0 V so the cart stops before the next one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from hw.sim_config import DaqParams
from labd.core.errors import ConfigError
from sysid.config import FrictionTestConfig, StepTestConfig

Directions = Literal["both", "forward", "backward"]
Segment = tuple[float, float, float]  # (duration_s, start_volts, end_volts)


def daq_limit_v(max_volts: float, sim_daq: DaqParams | None = None) -> float:
    """The largest |volts| a step may command: the safety clamp ``max_volts`` (``safety.max_volts``) and,
    on the simulator, its DAQ's range (``sim.daq``).
    """
    return max_volts if sim_daq is None else min(max_volts, sim_daq.range_v)


@dataclass(frozen=True)
class StepTestDesign:
    """Voltage steps on blocks ((5.27)–(5.28)): each level, in the chosen directions, ``repeat`` times."""

    levels_v: tuple[float, ...]
    directions: Directions = "both"
    duration_each_s: float = 3.0
    rest_s: float = 2.0
    lead_in_s: float = 0.5
    repeat: int = 1

    @classmethod
    def from_config(
        cls,
        cfg: StepTestConfig,
        *,
        volts: Sequence[float] | None = None,
        duration_each_s: float | None = None,
        rest_s: float | None = None,
        repeat: int | None = None,
        directions: Directions | None = None,
    ) -> StepTestDesign:
        """The config's defaults with any of them replaced (command-line or request values)."""
        return cls(
            levels_v=tuple(float(v) for v in (cfg.volts if volts is None else volts)),
            directions=cfg.directions if directions is None else directions,
            duration_each_s=cfg.duration_each_s if duration_each_s is None else float(duration_each_s),
            rest_s=cfg.rest_s if rest_s is None else float(rest_s),
            lead_in_s=cfg.lead_in_s,
            repeat=cfg.repeat if repeat is None else int(repeat),
        )

    def validate(self, max_volts: float) -> None:
        """Refuse a design the rig cannot run (ConfigError naming the value and the limit)."""
        if not self.levels_v:
            raise ConfigError("volts: no step voltages given")
        for v in self.levels_v:
            if not math.isfinite(v) or v == 0.0:
                raise ConfigError(f"volts: {v!r} is not a step (non-zero, finite DAQ volts)")
            if abs(v) > max_volts:
                raise ConfigError(
                    f"volts: {v:g} V is outside the DAQ range ±{max_volts:g} V; volts are DAQ volts "
                    f"(the amplifier multiplies them by its gain: the thesis's 12 V at the motor is 4 V)"
                )
        if self.repeat < 1:
            raise ConfigError(f"repeat: {self.repeat!r} is not >= 1")
        for name, value in (
            ("duration_each_s", self.duration_each_s),
            ("rest_s", self.rest_s),
            ("lead_in_s", self.lead_in_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: {value!r} is not > 0 (s)")
        if self.directions not in ("both", "forward", "backward"):
            raise ConfigError(f"directions: {self.directions!r} is not one of both, forward, backward")

    def series_v(self) -> list[float]:
        """The signed step voltages in the order they run."""
        signs = {"both": (1.0, -1.0), "forward": (1.0,), "backward": (-1.0,)}[self.directions]
        return [s * abs(v) for _ in range(self.repeat) for v in self.levels_v for s in signs]

    def segments(self) -> list[Segment]:
        segs: list[Segment] = [(self.lead_in_s, 0.0, 0.0)]
        for v in self.series_v():
            segs += [(self.duration_each_s, v, v), (self.rest_s, 0.0, 0.0)]
        return segs

    @property
    def duration_s(self) -> float:
        return sum(d for d, _, _ in self.segments())

    def as_dict(self) -> dict[str, object]:
        return {
            "levels_v": list(self.levels_v),
            "directions": self.directions,
            "duration_each_s": self.duration_each_s,
            "rest_s": self.rest_s,
            "lead_in_s": self.lead_in_s,
            "repeat": self.repeat,
            "series_v": self.series_v(),
        }


@dataclass(frozen=True)
class FrictionTestDesign:
    """Slow triangular ramps 0 → ±peak → 0 in each direction, on blocks (breakaway and sliding levels)."""

    peak_volts: float = 2.0
    ramp_s: float = 8.0
    rest_s: float = 2.0
    lead_in_s: float = 0.5
    repeat: int = 1

    @classmethod
    def from_config(
        cls,
        cfg: FrictionTestConfig,
        *,
        peak_volts: float | None = None,
        ramp_s: float | None = None,
        repeat: int | None = None,
    ) -> FrictionTestDesign:
        return cls(
            peak_volts=cfg.peak_volts if peak_volts is None else float(peak_volts),
            ramp_s=cfg.ramp_s if ramp_s is None else float(ramp_s),
            rest_s=cfg.rest_s,
            repeat=cfg.repeat if repeat is None else int(repeat),
        )

    def validate(self, max_volts: float) -> None:
        if not (math.isfinite(self.peak_volts) and self.peak_volts > 0):
            raise ConfigError(f"peak_volts: {self.peak_volts!r} is not > 0 (DAQ volts)")
        if self.peak_volts > max_volts:
            raise ConfigError(f"peak_volts: {self.peak_volts:g} V is outside the DAQ range ±{max_volts:g} V")
        if self.repeat < 1:
            raise ConfigError(f"repeat: {self.repeat!r} is not >= 1")
        for name, value in (("ramp_s", self.ramp_s), ("rest_s", self.rest_s)):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: {value!r} is not > 0 (s)")

    def series_v(self) -> list[float]:
        """The signed peak of each ramp in the order they run."""
        return [s * self.peak_volts for _ in range(self.repeat) for s in (1.0, -1.0)]

    def segments(self) -> list[Segment]:
        segs: list[Segment] = [(self.lead_in_s, 0.0, 0.0)]
        for peak in self.series_v():
            segs += [(self.ramp_s, 0.0, peak), (self.ramp_s, peak, 0.0), (self.rest_s, 0.0, 0.0)]
        return segs

    @property
    def duration_s(self) -> float:
        return sum(d for d, _, _ in self.segments())

    def as_dict(self) -> dict[str, object]:
        return {
            "peak_volts": self.peak_volts,
            "ramp_s": self.ramp_s,
            "rest_s": self.rest_s,
            "lead_in_s": self.lead_in_s,
            "repeat": self.repeat,
            "series_v": self.series_v(),
        }
