"""Discrete Luenberger observers: any rig's, on its model linearised about its operating point (thesis
Chapter 5; the cart's unrolled fast path, :mod:`rigs.cart.observer`, is tested equal to it).

The continuous model ẋ = A x + B u (the rig's ``linearized()``) is discretised exactly at the tick
period (zero-order hold), and a *current* estimator is built on it: with measured y = C x,

    x̂⁻ = A_d x̂ + B_d u,    x̂ = x̂⁻ + L (y − C x̂⁻),

so the estimation error evolves as e ← (A_d − L C A_d) e, whose eigenvalues are placed at
z = exp(p T) for the configured continuous poles p. u is the voltage the *frictionless* model should
see: the applied voltage minus the friction feed-forward (docs/thesis.md; fed the full voltage,
every variant studied diverged). The state is (q, q̇); the cart's update runs on plain floats.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from controllers.model import FloatArray
from labd.core.errors import ConfigError


def discretize(a: FloatArray, b: FloatArray, period_s: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretisation (A_d, B_d) = (e^{AT}, ∫₀ᵀ e^{As} ds B) via one matrix exponential."""
    n, m = a.shape[0], b.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a
    aug[:n, n:] = b
    # scipy is imported at design time, not with the module: describing a rig (`labd rigs`) needs none
    import scipy.linalg

    e = scipy.linalg.expm(aug * period_s)
    return e[:n, :n], e[:n, n:]


def observer_gain(a_d: FloatArray, c: FloatArray, poles_z: Sequence[complex]) -> FloatArray:
    """L (n × p) with eig(A_d − L C A_d) = poles_z, by scipy.signal.place_poles on the dual pair."""
    import scipy.signal

    res = scipy.signal.place_poles(a_d.T, (c @ a_d).T, np.asarray(poles_z))
    gain: FloatArray = np.asarray(res.gain_matrix).T
    return gain


class LinearObserver:
    """State estimate (q̂, q̂̇) of any linearised rig from its measured coordinates and inputs."""

    def __init__(
        self, a: FloatArray, b: FloatArray, c: FloatArray, poles: Sequence[float], period_s: float
    ) -> None:
        n2 = a.shape[0]
        if period_s <= 0:
            raise ConfigError(f"observer period {period_s} s must be > 0")
        if len(poles) != n2 or any(not (p < 0 and math.isfinite(p)) for p in poles):
            raise ConfigError(f"observer.poles {list(poles)} must be {n2} finite numbers < 0 (1/s)")
        self.c = np.asarray(c, dtype=float)
        self.period_s = period_s
        self.poles_s = tuple(float(p) for p in poles)
        self.poles_z = tuple(math.exp(p * period_s) for p in self.poles_s)
        self.a_d, self.b_d = discretize(a, b, period_s)
        try:
            self.gain = observer_gain(self.a_d, self.c, self.poles_z)
        except ValueError as err:
            raise ConfigError(f"observer.poles {list(poles)}: the gain design failed: {err}") from err
        self.set_gain(self.gain)
        self.reset()

    def set_gain(self, gain: FloatArray) -> None:
        """Use another gain L (2n × p); rebuilds the update matrices."""
        n2, p = self.a_d.shape[0], self.c.shape[0]
        gain = np.asarray(gain, dtype=float).reshape(n2, p)
        i_lc = np.eye(n2) - gain @ self.c
        self._set_update(gain, i_lc @ self.a_d, i_lc @ self.b_d)

    def _set_update(self, gain: FloatArray, fm: FloatArray, gm: FloatArray) -> None:
        """Take the update x̂ ← F x̂ + G u + L y as given (no arithmetic: a recorded design stays exact)."""
        self.gain = gain
        self._fm = fm
        self._gm = gm
        self._lm = gain

    def design_products(self) -> dict[str, FloatArray]:
        """The build-time results the tick reads (controllers.design): F = (I − LC) A_d, G, L; A_d, B_d."""
        return {
            "a_d": self.a_d,
            "b_d": self.b_d,
            "gain": self.gain,
            "update_f": self._fm,
            "update_g": self._gm,
        }

    def use_design(self, products: Mapping[str, FloatArray]) -> None:
        """Run on recorded products (controllers.design) instead of this machine's LAPACK results."""
        self.a_d, self.b_d = products["a_d"], products["b_d"]
        self._set_update(products["gain"], products["update_f"], products["update_g"])

    def error_matrix(self) -> FloatArray:
        """A_d − L C A_d: the estimation error's one-tick transition matrix."""
        return np.asarray(self.a_d - self.gain @ self.c @ self.a_d)

    def reset(self) -> None:
        self.estimate = [0.0] * self.a_d.shape[0]
        self._started = False

    def initialize(self, state: Sequence[float]) -> None:
        """Start from a known estimate (the next update is a normal step from it)."""
        self.estimate = [float(v) for v in state]
        self._started = True

    def _start(self, measured: Sequence[float]) -> list[float]:
        """The first step after :meth:`reset`: measured coordinates where sensed, the rest at rest."""
        n2 = self.a_d.shape[0]
        est = [0.0] * n2
        for row, y in zip(self.c, measured, strict=True):
            est[int(np.argmax(row))] = float(y)
        self.estimate = est
        self._started = True
        return est

    def step(self, measured: Sequence[float], model_input: Sequence[float]) -> list[float]:
        """One tick: predict with the previous tick's model input, correct with this tick's measurement."""
        if not self._started:
            return self._start(measured)
        x = np.asarray(self.estimate)
        est = (
            self._fm @ x
            + self._gm @ np.asarray(model_input, dtype=float)
            + self._lm @ np.asarray(measured, dtype=float)
        )
        self.estimate = est.tolist()
        return self.estimate
