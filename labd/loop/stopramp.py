"""The stop ramp: a stop request brings each input's command to 0 V over ``safety.stop_ramp_s``."""

from __future__ import annotations

import math
from collections.abc import Sequence

from labd.safety import SafetyMonitor


class StopRamp:
    """An envelope from each input's last applied magnitude down to 0 V, one step per tick; an abort
    is a ramp of no ticks (0 V on the next tick, no slew limit)."""

    def __init__(self, safety: SafetyMonitor, ramp_ticks: int, n_inputs: int) -> None:
        self.safety = safety
        self.ramp_ticks = ramp_ticks
        self.active = False
        self.left = 0
        self.volts = [0.0] * n_inputs

    def start(self, applied: Sequence[float]) -> None:
        self.active = True
        self.left = self.ramp_ticks
        self.volts = [abs(a) for a in applied]

    def abort(self) -> None:
        self.active = True
        self.left = 0

    @property
    def done(self) -> bool:
        return self.active and self.left <= 0

    def step(self, commands: list[float], t_s: float) -> list[float]:
        """This tick's commands inside the envelope, then the safety limits."""
        safety = self.safety
        if not all(math.isfinite(v) for v in commands):
            applied = safety.limit(commands, t_s)  # latches NON_FINITE, 0 V
        elif self.left <= 1:
            applied = safety.zero()  # the end of the ramp, or an abort: 0 V now, no slew
        else:
            frac = (self.left - 1) / self.ramp_ticks
            ramped = []
            for v, r in zip(commands, self.volts, strict=True):
                env = r * frac
                ramped.append(v if -env <= v <= env else math.copysign(env, v))
            applied = safety.limit(ramped, t_s)
        self.left -= 1
        return applied
