"""The cart's Luenberger observer, unrolled on plain floats (the fast path of
:class:`controllers.observer.LinearObserver`, tested equal to it): (x̂, θ̂, ẋ̂, θ̇̂) from both encoders.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from controllers.model import FloatArray
from controllers.observer import LinearObserver
from rigs.cart.model import CartPendulumModel

#: y = C x: the encoders measure cart position and pendulum angle
MEASUREMENT_MATRIX = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


class LuenbergerObserver(LinearObserver):
    """The cart's observer: (x̂, θ̂, ẋ̂, θ̇̂) from both encoders, unrolled on plain floats."""

    def __init__(self, model: CartPendulumModel, poles: Sequence[float], period_s: float) -> None:
        a, b = model.linearized()
        super().__init__(a, b, MEASUREMENT_MATRIX, poles, period_s)

    def _set_update(self, gain: FloatArray, fm: FloatArray, gm: FloatArray) -> None:
        """The update as plain-float rows (the cart's fast path)."""
        super()._set_update(gain, fm, gm)
        self._f = [[float(v) for v in row] for row in self._fm]
        self._g = [float(v) for v in self._gm[:, 0]]
        self._l = [[float(v) for v in row] for row in self.gain]
        self._rows = tuple((*self._f[i], self._g[i], *self._l[i]) for i in range(4))

    def update(self, cart_position_m: float, pendulum_angle_rad: float, model_input: float) -> list[float]:
        """One tick from the two encoder positions and the model's input (see :meth:`step`)."""
        return self.step((cart_position_m, pendulum_angle_rad), (model_input,))

    def step(self, measured: Sequence[float], model_input: Sequence[float]) -> list[float]:
        """One tick: predict with the previous tick's model input, correct with this tick's y.

        The first update after :meth:`reset` starts the estimate at the measurement, at rest. Written out
        row by row (the cart's fast path); the sums run in the generic update's order.
        """
        y0, y1 = measured[0], measured[1]
        if not self._started:
            self.estimate = [y0, y1, 0.0, 0.0]
            self._started = True
            return self.estimate
        x0, x1, x2, x3 = self.estimate
        u = model_input[0]
        r0, r1, r2, r3 = self._rows
        self.estimate = [
            r0[0] * x0 + r0[1] * x1 + r0[2] * x2 + r0[3] * x3 + r0[4] * u + r0[5] * y0 + r0[6] * y1,
            r1[0] * x0 + r1[1] * x1 + r1[2] * x2 + r1[3] * x3 + r1[4] * u + r1[5] * y0 + r1[6] * y1,
            r2[0] * x0 + r2[1] * x1 + r2[2] * x2 + r2[3] * x3 + r2[4] * u + r2[5] * y0 + r2[6] * y1,
            r3[0] * x0 + r3[1] * x1 + r3[2] * x2 + r3[3] * x3 + r3[4] * u + r3[5] * y0 + r3[6] * y1,
        ]
        return self.estimate
