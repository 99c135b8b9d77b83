"""The extended Kalman filter's tick (controllers.observer_extended.ExtendedObserver.step) compiled, for
any rig with model kernels.

A template like :mod:`controllers.dla_kernel`: ``accelerations`` is a placeholder that
:func:`controllers.kernel_build.bind` rebinds to the rig's compiled q̈ (:mod:`controllers.model_kernels`)
in a generated copy. The same predict and correct steps, in the same order, as the reference, which stays
the readable version and the one the tests compare against.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from controllers.model import FloatArray

# the rig's function, bound in each generated copy
accelerations: Any = None


@njit(cache=True)
def _rate(x: FloatArray, force: FloatArray, n: int, p: FloatArray) -> FloatArray:
    """ẋ of (2.1) under the generalised force B u."""
    out = np.empty(2 * n)
    out[:n] = x[n:]
    out[n:] = accelerations(x[:n].copy(), x[n:].copy(), force, p)
    return out


@njit(cache=True)
def _advance(x: FloatArray, force: FloatArray, n: int, h: float, substeps: int,
             p: FloatArray) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """x one period on (RK4, the force held) and ẋ at the start."""
    f0 = _rate(x, force, n, p)
    k1 = f0
    for i in range(substeps):
        if i:
            k1 = _rate(x, force, n, p)
        k2 = _rate(x + 0.5 * h * k1, force, n, p)
        k3 = _rate(x + 0.5 * h * k2, force, n, p)
        k4 = _rate(x + h * k3, force, n, p)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x, f0


@njit(cache=True)
def _transition(x: FloatArray, force: FloatArray, f0: FloatArray, n: int, period_s: float,
                eye: FloatArray, p: FloatArray) -> FloatArray:  # fmt: skip
    """Φ ≈ e^{A T} to third order, the lower half of A by forward differences."""
    n2 = 2 * n
    a = np.zeros((n2, n2))
    for i in range(n):
        a[i, n + i] = 1.0
    for j in range(n2):
        step = 1e-6 * max(1.0, abs(x[j]))
        dx = x.copy()
        dx[j] += step
        a[n:, j] = (accelerations(dx[:n].copy(), dx[n:].copy(), force, p) - f0[n:]) / step
    at = a * period_s
    at2 = at @ at
    return eye + at + at2 / 2.0 + at2 @ at / 6.0


@njit(cache=True)
def step(x0: FloatArray, cov: FloatArray, force: FloatArray, y: FloatArray, c: FloatArray,
         q_noise: FloatArray, r_noise: FloatArray, eye: FloatArray, n: int, period_s: float, h: float,
         substeps: int, p: FloatArray) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """One predict and correct: the new estimate and its covariance (symmetrised Joseph form)."""
    x_pred, f0 = _advance(x0, force, n, h, substeps, p)
    phi = _transition(x0, force, f0, n, period_s, eye, p)
    p_pred = phi @ cov @ np.ascontiguousarray(phi.T) + q_noise
    ct = np.ascontiguousarray(c.T)
    pct = p_pred @ ct
    gain = np.ascontiguousarray(np.linalg.solve(c @ pct + r_noise, np.ascontiguousarray(pct.T)).T)
    x = x_pred + gain @ (y - c @ x_pred)
    i_kc = eye - gain @ c
    new = i_kc @ p_pred @ np.ascontiguousarray(i_kc.T) + gain @ r_noise @ np.ascontiguousarray(gain.T)
    return x, 0.5 * (new + np.ascontiguousarray(new.T))


@njit(cache=True)
def step_into(x0: FloatArray, cov: FloatArray, force: FloatArray, y: FloatArray, c: FloatArray,
              q_noise: FloatArray, r_noise: FloatArray, eye: FloatArray, n: int, period_s: float, h: float,
              substeps: int, p: FloatArray) -> None:  # fmt: skip
    """:func:`step` with the new estimate and covariance written over ``x0`` and ``cov``: two new arrays
    handed back to Python cost more than the copies."""
    x, new = step(x0, cov, force, y, c, q_noise, r_noise, eye, n, period_s, h, substeps, p)
    x0[:] = x
    cov[:, :] = new
