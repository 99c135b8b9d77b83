"""The cart's (5.26) q̈ and the extended Kalman filter's prediction on it as compiled functions.

:func:`predict` is :meth:`controllers.observer_extended.ExtendedObserver`'s RK4 prediction and its
forward-difference Jacobian for the cart, the same element-wise operations in the same order as the
numpy methods (``CartPendulumModel.accelerations``, ``ExtendedObserver._advance`` and
``_transition``), so the same bits: numba without fastmath contracts nothing into fused multiply-adds,
and sin and cos are libm's either way. The filter's matrix products stay numpy's (BLAS). Tests hold
the two bit for bit.

Parameter array (:func:`params`): M₁₁ = A1 + A2, m_p l/2, J, A3, g.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rigs.base import FloatArray

P_M11, P_HALF_ML, P_INERTIA, P_A3, P_G = range(5)


def params(p: object) -> FloatArray:
    """The parameter array of a ``CartPendulumParams`` (its properties, computed as they compute)."""
    return np.array(
        [
            p.cart_mass_kg,  # type: ignore[attr-defined]
            p.half_ml,  # type: ignore[attr-defined]
            p.pendulum_inertia_kgm2,  # type: ignore[attr-defined]
            p.a3_ns_per_m,  # type: ignore[attr-defined]
            p.gravity_mps2,  # type: ignore[attr-defined]
        ],
        dtype=float,
    )


@njit(cache=True)
def accelerations(q: FloatArray, dq: FloatArray, force_n: float, p: FloatArray) -> FloatArray:
    """q̈ of (5.26) under a force on the cart row (CartPendulumModel.accelerations, physical C)."""
    half_ml = p[P_HALF_ML]
    s, c = math.sin(q[1]), math.cos(q[1])
    m11, m12, m22 = p[P_M11], -half_ml * c, p[P_INERTIA]
    rhs1 = force_n - p[P_A3] * dq[0] - half_ml * s * dq[1] * dq[1]
    rhs2 = half_ml * p[P_G] * s
    det = m11 * m22 - m12 * m12
    out = np.empty(2)
    out[0] = (m22 * rhs1 - m12 * rhs2) / det
    out[1] = (m11 * rhs2 - m12 * rhs1) / det
    return out


@njit(cache=True)
def _rate(x: FloatArray, force_n: float, p: FloatArray) -> FloatArray:
    out = np.empty(4)
    out[:2] = x[2:]
    out[2:] = accelerations(x[:2], x[2:], force_n, p)
    return out


@njit(cache=True)
def predict(
    x: FloatArray, force_n: float, h: float, substeps: int, p: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(x advanced one period by ``substeps`` RK4 steps of ``h``, ẋ at x, A = ∂ẋ/∂x at x by forward
    differences), as ExtendedObserver._advance and the first half of _transition."""
    f0 = _rate(x, force_n, p)
    k1 = f0
    xs = x
    for i in range(substeps):
        if i:
            k1 = _rate(xs, force_n, p)
        k2 = _rate(xs + 0.5 * h * k1, force_n, p)
        k3 = _rate(xs + 0.5 * h * k2, force_n, p)
        k4 = _rate(xs + h * k3, force_n, p)
        xs = xs + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    a = np.zeros((4, 4))
    a[0, 2] = a[1, 3] = 1.0
    for j in range(4):
        ax = abs(x[j])
        step = 1e-6 * (ax if ax > 1.0 else 1.0)  # Python's max(1.0, |x|), NaN included
        dx = x.copy()
        dx[j] += step
        a[2:, j] = (accelerations(dx[:2], dx[2:], force_n, p) - f0[2:]) / step
    return xs, f0, a
