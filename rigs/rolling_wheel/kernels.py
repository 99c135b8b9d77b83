"""(4.1)–(4.3) and the schemes' u₂ as compiled functions (controllers.model_kernels), as model.py has them.

Parameter array: mR², m g R, R.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers.model import FloatArray

P_MR2, P_MGR, P_R = range(3)


@njit(cache=True)
def mass(q: FloatArray, p: FloatArray) -> FloatArray:
    k = p[P_MR2]
    s, c = math.sin(q[1]), math.cos(q[1])
    out = np.zeros((3, 3))
    out[0, 0] = 1.5 * k
    out[0, 2] = out[2, 0] = 1.5 * k * s
    out[1, 1] = 1.25 * k
    out[2, 2] = k * (6.0 - 5.0 * c * c) / 4.0
    return out


@njit(cache=True)
def coriolis(q: FloatArray, dq: FloatArray, p: FloatArray) -> FloatArray:
    k = p[P_MR2]
    s, c = math.sin(q[1]), math.cos(q[1])
    dpsi, dphi = dq[0], dq[2]
    out = np.zeros((3, 3))
    out[0, 1] = 2.5 * k * c * dphi
    out[1, 2] = k * (-1.5 * c * dpsi - 1.25 * s * c * dphi)
    out[2, 1] = 0.5 * k * c * (dpsi + 5.0 * s * dphi)
    return out


@njit(cache=True)
def gravity(q: FloatArray, p: FloatArray) -> FloatArray:
    out = np.zeros(3)
    out[1] = -p[P_MGR] * math.sin(q[1])
    return out


@njit(cache=True)
def accelerations(q: FloatArray, dq: FloatArray, force: FloatArray, p: FloatArray) -> FloatArray:
    k, mgr = p[P_MR2], p[P_MGR]
    s, c = math.sin(q[1]), math.cos(q[1])
    dpsi, dth, dphi = dq[0], dq[1], dq[2]
    r0 = force[0] - 2.5 * k * c * dphi * dth
    r1 = force[1] - k * (-1.5 * c * dpsi - 1.25 * s * c * dphi) * dphi + mgr * s
    r2 = force[2] - 0.5 * k * c * (dpsi + 5.0 * s * dphi) * dth
    a, b, e = 1.5 * k, 1.5 * k * s, k * (6.0 - 5.0 * c * c) / 4.0
    det = a * e - b * b
    out = np.empty(3)
    out[0] = (e * r0 - b * r2) / det
    out[1] = r1 / (1.25 * k)
    out[2] = (a * r2 - b * r0) / det
    return out


@njit(cache=True)
def auxiliary_rates(q: FloatArray, dq: FloatArray, p: FloatArray) -> FloatArray:
    speed = p[P_R] * dq[0]
    out = np.empty(2)
    out[0] = speed * math.cos(q[2])
    out[1] = speed * math.sin(q[2])
    return out


@njit(cache=True)
def _dot3(a: FloatArray, b: FloatArray) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def u2_inverse_dynamics(
    q: FloatArray,
    dq: FloatArray,
    q_d: FloatArray,
    dq_d: FloatArray,
    ddq_d: FloatArray,
    lam: FloatArray,
    gamma: float,
    p: FloatArray,
) -> FloatArray:
    """Scheme 1: minus the φ row of (2.2) without u₂ (RollingWheelRig.lower_row)."""
    e = q - q_d
    de = dq - dq_d
    dq_r = dq_d - lam * e
    ddq_r = ddq_d - lam * de
    s = dq - dq_r
    mrow = mass(q, p)[2]
    crow = coriolis(q, dq, p)[2]  # C_D = 0 on the thesis's wheel
    g2 = gravity(q, p)[2]
    out = np.empty(1)
    out[0] = -(_dot3(mrow, ddq_r) + _dot3(crow, dq_r) - gamma * _dot3(mrow, s) + g2)
    return out


@njit(cache=True)
def u2_zero(
    q: FloatArray,
    dq: FloatArray,
    q_d: FloatArray,
    dq_d: FloatArray,
    ddq_d: FloatArray,
    lam: FloatArray,
    gamma: float,
    p: FloatArray,
) -> FloatArray:
    """Scheme 2: u₂ = 0."""
    return np.zeros(1)
