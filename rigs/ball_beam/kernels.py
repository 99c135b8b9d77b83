"""(3.3) and (3.5) as compiled functions (controllers.model_kernels), the same arithmetic as model.py.

Parameter array: Ī + 7/5 m R_o², m, 7/5 m R_o, 7/5 m, C_d, g, R_o.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers.model import FloatArray

P_I0, P_M, P_M75RO, P_M75, P_CD, P_G, P_RO = range(7)


@njit(cache=True)
def mass(q: FloatArray, p: FloatArray) -> FloatArray:
    r = q[1]
    out = np.empty((2, 2))
    out[0, 0] = p[P_I0] + p[P_M] * r * r
    out[0, 1] = out[1, 0] = -p[P_M75RO]
    out[1, 1] = p[P_M75]
    return out


@njit(cache=True)
def coriolis(q: FloatArray, dq: FloatArray, p: FloatArray) -> FloatArray:
    mr = p[P_M] * q[1]
    out = np.empty((2, 2))
    out[0, 0] = mr * dq[1]
    out[0, 1] = mr * dq[0]
    out[1, 0] = -mr * dq[0]
    out[1, 1] = 0.0
    return out


@njit(cache=True)
def gravity(q: FloatArray, p: FloatArray) -> FloatArray:
    mg = p[P_M] * p[P_G]
    c, s = math.cos(q[0]), math.sin(q[0])
    out = np.empty(2)
    out[0] = q[1] * mg * c - p[P_RO] * mg * s
    out[1] = mg * s
    return out


@njit(cache=True)
def accelerations(q: FloatArray, dq: FloatArray, force: FloatArray, p: FloatArray) -> FloatArray:
    m, r = p[P_M], q[1]
    dth, dr = dq[0], dq[1]
    mg = m * p[P_G]
    c, s = math.cos(q[0]), math.sin(q[0])
    rhs0 = force[0] - 2.0 * m * r * dr * dth - (r * mg * c - p[P_RO] * mg * s)
    rhs1 = force[1] + m * r * dth * dth - p[P_CD] * dr - mg * s
    m11, m12, m22 = p[P_I0] + m * r * r, -p[P_M75RO], p[P_M75]
    det = m11 * m22 - m12 * m12
    out = np.empty(2)
    out[0] = (m22 * rhs0 - m12 * rhs1) / det
    out[1] = (m11 * rhs1 - m12 * rhs0) / det
    return out


@njit(cache=True)
def u2(
    q: FloatArray,
    dq: FloatArray,
    q_d: FloatArray,
    dq_d: FloatArray,
    ddq_d: FloatArray,
    lam: FloatArray,
    gamma: float,
    p: FloatArray,
) -> FloatArray:
    m, l2 = p[P_M], lam[1]
    e_r, de_r = q[1] - q_d[1], dq[1] - dq_d[1]
    out = np.empty(1)
    out[0] = (
        -m * p[P_G] * math.sin(q[0])
        + m * q[1] * dq[0] * dq_d[0]
        + p[P_CD] * (-dq_d[1] + l2 * e_r)
        - p[P_M75] * (ddq_d[1] - l2 * de_r)
    )
    return out
