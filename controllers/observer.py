"""Discrete Luenberger observer on the cart model linearised about upright (thesis Chapter 5).

The continuous model ẋ = A x + B u (``CartPendulumModel.linearized``) is discretised exactly at the
tick period (zero-order hold), and a *current* estimator is built on it: with measured y = (x, θ),

    x̂⁻ = A_d x̂ + B_d u,    x̂ = x̂⁻ + L (y − C x̂⁻),

so the estimation error evolves as e ← (A_d − L C A_d) e, whose eigenvalues are placed at
z = exp(p T) for the configured continuous poles p. u is the voltage the *frictionless* model should
see: the applied voltage minus the friction feed-forward (docs/thesis.md; fed the full voltage, every
variant studied diverged). The update runs on plain floats.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg
import scipy.signal

from controllers.model import CartPendulumModel, FloatArray
from labd.errors import ConfigError

#: y = C x: the encoders measure cart position and pendulum angle
MEASUREMENT_MATRIX = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


def discretize(a: FloatArray, b: FloatArray, period_s: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretisation (A_d, B_d) = (e^{AT}, ∫₀ᵀ e^{As} ds B) via one matrix exponential."""
    n, m = a.shape[0], b.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a
    aug[:n, n:] = b
    e = scipy.linalg.expm(aug * period_s)
    return e[:n, :n], e[:n, n:]


def observer_gain(a_d: FloatArray, c: FloatArray, poles_z: Sequence[complex]) -> FloatArray:
    """L (n × p) with eig(A_d − L C A_d) = poles_z, by scipy.signal.place_poles on the dual pair."""
    res = scipy.signal.place_poles(a_d.T, (c @ a_d).T, np.asarray(poles_z))
    gain: FloatArray = np.asarray(res.gain_matrix).T
    return gain


class LuenbergerObserver:
    """State estimate (x̂, θ̂, ẋ̂, θ̇̂) from encoder positions and the model's input."""

    def __init__(self, model: CartPendulumModel, poles: Sequence[float], period_s: float) -> None:
        if period_s <= 0:
            raise ConfigError(f"observer period {period_s} s must be > 0")
        if any(not p < 0 for p in poles):
            raise ConfigError(f"observer poles {list(poles)} must all be < 0 (1/s)")
        self.period_s = period_s
        self.poles_s = tuple(float(p) for p in poles)
        self.poles_z = tuple(math.exp(p * period_s) for p in self.poles_s)
        a, b = model.linearized()
        self.a_d, self.b_d = discretize(a, b, period_s)
        self.gain = observer_gain(self.a_d, MEASUREMENT_MATRIX, self.poles_z)
        self.set_gain(self.gain)
        self.reset()

    def set_gain(self, gain: FloatArray) -> None:
        """Use another gain L (4 × 2), e.g. from an independent design; rebuilds the update matrices."""
        gain = np.asarray(gain, dtype=float).reshape(4, 2)
        self.gain = gain
        i_lc = np.eye(4) - gain @ MEASUREMENT_MATRIX
        self._f = [[float(v) for v in row] for row in i_lc @ self.a_d]
        self._g = [float(v) for v in (i_lc @ self.b_d)[:, 0]]
        self._l = [[float(v) for v in row] for row in gain]

    def error_matrix(self) -> FloatArray:
        """A_d − L C A_d: the estimation error's one-tick transition matrix."""
        return np.asarray(self.a_d - self.gain @ MEASUREMENT_MATRIX @ self.a_d)

    def reset(self) -> None:
        self.estimate = [0.0, 0.0, 0.0, 0.0]
        self._started = False

    def initialize(self, state: Sequence[float]) -> None:
        """Start from a known estimate (the next update is a normal step from it)."""
        self.estimate = [float(v) for v in state]
        self._started = True

    def update(self, cart_position_m: float, pendulum_angle_rad: float, model_input: float) -> list[float]:
        """One tick: predict with the previous tick's model input, correct with this tick's y.

        The first update after :meth:`reset` starts the estimate at the measurement, at rest.
        """
        if not self._started:
            self.estimate = [cart_position_m, pendulum_angle_rad, 0.0, 0.0]
            self._started = True
            return self.estimate
        x0, x1, x2, x3 = self.estimate
        f, g, lg = self._f, self._g, self._l
        y0, y1, u = cart_position_m, pendulum_angle_rad, model_input
        self.estimate = [
            f[i][0] * x0
            + f[i][1] * x1
            + f[i][2] * x2
            + f[i][3] * x3
            + g[i] * u
            + lg[i][0] * y0
            + lg[i][1] * y1
            for i in range(4)
        ]
        return self.estimate
