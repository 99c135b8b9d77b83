"""A Luenberger observer rescheduled on one axis: the rig linearised on a grid of that axis's position,
the gain placed at each point, the update interpolated between the two points around the estimate.

The ball and beam moves its ball along the whole beam: the beam's inertia Ī + 7/5 m R_o² + m r² (3.3)
grows by a third between r = 0 and r = 0.3 m, so one linearisation about r = 0 mis-predicts the beam.
At each design point s_k the rig is linearised about q₀ (the operating point with the scheduled axis at
s_k) and u₀, the input that holds the actuated rows there (b u₀ = G(q₀) over them); what is left of
ẋ(x₀, u₀) (zero at a true equilibrium) enters as a constant input. With the zero-order-hold model
(A_d, B_d, d) at s_k and the current-estimator gain L_k (poles z = exp(p T), as controllers/observer.py),

    x̂⁻ = x₀ + A_d (x̂ − x₀) + B_d (u − u₀) + d,    x̂ = x̂⁻ + L_k (y − C x̂⁻),

one affine map x̂ ← W_k [x̂; u; y; 1] per point. Between s_k and s_{k+1} the maps are blended linearly in
the previous estimate of the scheduled axis (clamped to the grid's ends). With ``mid_count`` it measures
from the middle of each count, as the extended observer does (controllers/observer_extended.py).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from controllers.model import FloatArray
from controllers.observer import discretize, observer_gain
from labd.core.errors import ConfigError

#: design points when the config gives no grid: this many across ± the axis's position limit
DEFAULT_POINTS = 9


class ScheduledObserver:
    """State estimate (q̂, q̂̇) of a rig from its measured coordinates, the gain scheduled on one axis."""

    def __init__(
        self,
        rig: Any,
        axis: str,
        grid: Sequence[float],
        poles: Sequence[float],
        period_s: float,
        count_steps: Sequence[float] | None = None,  # one count per sensor: measure from its middle
    ) -> None:
        n, m = rig.n, rig.m
        self.axis = rig.axis_index(axis)
        self.grid = [float(s) for s in grid]
        if len(self.grid) < 2 or any(b <= a for a, b in zip(self.grid, self.grid[1:], strict=False)):
            raise ConfigError(
                f"observer.scheduled.grid {self.grid} must hold at least 2 increasing values ({axis})"
            )
        if period_s <= 0:
            raise ConfigError(f"observer period {period_s} s must be > 0")
        if len(poles) != 2 * n or any(not (p < 0 and math.isfinite(p)) for p in poles):
            raise ConfigError(f"observer.poles {list(poles)} must be {2 * n} finite numbers < 0 (1/s)")
        self.c = np.asarray(rig.measurement_matrix(), dtype=float)
        poles_z = [math.exp(p * period_s) for p in poles]
        q_op, _ = rig.operating_point()
        b_gain = rig.input_gain
        eye = np.eye(2 * n)
        maps = []
        for s in self.grid:
            q0 = np.array(q_op, dtype=float)
            q0[self.axis] = s
            u0 = np.asarray(rig.gravity_vector(q0)[:m], dtype=float) / b_gain  # holds the actuated rows
            x0 = np.concatenate([q0, np.zeros(n)])
            a, b = rig.linearized(q0, u0)
            residual = rig.dynamics(0.0, x0, u0)  # ẋ at (x₀, u₀): zero at an equilibrium
            a_d, bc_d = discretize(a, np.column_stack([b, residual]), period_s)
            b_d, d = bc_d[:, :m], bc_d[:, m]
            try:
                gain = observer_gain(a_d, self.c, poles_z)
            except ValueError as err:
                raise ConfigError(
                    f"observer.poles {list(poles)}: the gain design failed at {axis} = {s:g}: {err}"
                ) from err
            i_lc = eye - gain @ self.c
            offset = i_lc @ (x0 - a_d @ x0 - b_d @ u0 + d)
            maps.append(np.column_stack([i_lc @ a_d, i_lc @ b_d, gain, offset]))
        self.maps: list[FloatArray] = maps
        self.gains: list[FloatArray] = [w[:, 2 * n + m : -1] for w in maps]
        self._n2 = 2 * n
        steps = count_steps if count_steps is not None else [0.0] * self.c.shape[0]
        self.half_count = [0.5 * float(v) for v in steps]
        self.reset()

    @classmethod
    def for_rig(
        cls, rig: Any, poles: Sequence[float], period_s: float, settings: Any, scales: Sequence[Any] = ()
    ) -> ScheduledObserver:
        """From ``[observer.scheduled]``: the axis (default the first unactuated one) and its grid (default
        :data:`DEFAULT_POINTS` across ± the axis's position limit); with ``mid_count`` a count of each
        sensor from its scale (``scales``: the rig's sensor scales)."""
        axis = settings.axis or next(a.name for a in rig.axes if not a.actuated)
        rig.axis_index(axis)  # an axis the rig does not have is refused naming its axes
        grid = settings.grid
        if grid is None:
            limit = rig.limits().axes.get(axis)
            if limit is None or limit.position is None:
                raise ConfigError(
                    f"observer.scheduled.grid: rig {rig.name} has no position limit on {axis}: set the grid"
                )
            grid = np.linspace(-limit.position, limit.position, DEFAULT_POINTS).tolist()
        steps = None
        if settings.mid_count:
            steps = [1.0 / s.counts_per_unit for s in scales]
        return cls(rig, axis, grid, poles, period_s, steps)

    def design_products(self) -> dict[str, FloatArray]:
        """The build-time results the tick reads (controllers.design): W_k at each design point."""
        return {"maps": np.stack(self.maps)}

    def use_design(self, products: Mapping[str, FloatArray]) -> None:
        """Run on recorded products (controllers.design) instead of this machine's LAPACK results."""
        m = self.maps[0].shape[1] - self._n2 - self.c.shape[0] - 1
        self.maps = [np.array(w) for w in products["maps"]]
        self.gains = [w[:, self._n2 + m : -1] for w in self.maps]

    def reset(self) -> None:
        self.estimate = [0.0] * self._n2
        self._started = False

    def initialize(self, state: Sequence[float]) -> None:
        """Start from a known estimate (the next update is a normal step from it)."""
        self.estimate = [float(v) for v in state]
        self._started = True

    def map_at(self, s: float) -> FloatArray:
        """W(s): the update blended between the design points around s (clamped to the grid)."""
        grid = self.grid
        if s <= grid[0]:
            return self.maps[0]
        if s >= grid[-1]:
            return self.maps[-1]
        k = bisect.bisect_right(grid, s) - 1
        w = (s - grid[k]) / (grid[k + 1] - grid[k])
        return np.asarray((1.0 - w) * self.maps[k] + w * self.maps[k + 1])

    def step(self, measured: Sequence[float], model_input: Sequence[float]) -> list[float]:
        """One tick: predict with the previous tick's model input, correct with this tick's measurement."""
        measured = [float(y) + h for y, h in zip(measured, self.half_count, strict=True)]
        if not self._started:  # measured coordinates where sensed, the rest at rest
            est = [0.0] * self._n2
            for row, y in zip(self.c, measured, strict=True):
                est[int(np.argmax(row))] = y
            self.estimate = est
            self._started = True
            return est
        w = self.map_at(self.estimate[self.axis])
        z = np.concatenate([self.estimate, model_input, measured, (1.0,)])
        self.estimate = (w @ z).tolist()
        return self.estimate
