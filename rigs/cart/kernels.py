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
from rigs.cart.model import CartPendulumParams

P_M11, P_HALF_ML, P_INERTIA, P_A3, P_G = range(5)


def params(p: CartPendulumParams) -> FloatArray:
    """The parameter array of the cart's constants (its properties, computed as they compute them)."""
    return np.array([p.cart_mass_kg, p.half_ml, p.pendulum_inertia_kgm2, p.a3_ns_per_m, p.gravity_mps2])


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


# --- the cart's closed-form DLA law (rigs.cart.dla.CartDla) ---------------------------------------------
#: CartDla's constants, in this order, in the law's parameter array
(L_HML, L_M11, L_M22, L_MARGIN, L_KF1, L_KF2, L_KF3, L_BETA, L_C22, L_L1, L_L2, L_GAMMA, L_HML_PHYS, L_G,
 L_J_PHYS, L_B, L_ALPHA1, L_A3, L_RK4, L_ROBUST, L_BOX, L_DET, L_FAULT) = range(23)  # fmt: skip
N_LAW = 23
#: what :func:`dla_tick` writes into its output array, in this order
(O_VOLTS, O_N1, O_N2, O_N3, O_N4, O_N5, O_THDD, O_S1, O_S2, O_U1, O_U2, O_F1, O_F2, O_P11, O_P21, O_I11,
 O_I12, O_I22) = range(18)  # fmt: skip
N_OUT = 18


@njit(cache=True)
def _pmin(a: float, b: float) -> float:
    """Python's ``min(a, b)`` to the bit (the first unless the second is smaller)."""
    return b if b < a else a


@njit(cache=True)
def _pmax(a: float, b: float) -> float:
    """Python's ``max(a, b)`` to the bit."""
    return b if b > a else a


@njit(cache=True)
def _dla_rates(
    k1: float, k2: float, k3: float, thd: float, dthd: float, th: float, dth: float, e1: float, de1: float,
    ddxd: float, dxd: float, c: float, sn: float, lp: FloatArray,
) -> tuple[int, tuple[float, ...]]:  # fmt: skip
    """(status, CartDla._rates' tuple): status 1 near the (2.19) singularity (the reference says why)."""
    b_hml = lp[L_HML]
    m11, m22 = lp[L_M11], lp[L_M22]
    m12 = -b_hml * c
    detm = m11 * m22 - m12 * m12
    i11, i12, i22 = m22 / detm, -m12 / detm, m11 / detm
    p11 = k1 * i11 + k2 * i12
    p12 = k1 * i12 + k2 * i22
    p21 = k2 * i11 + k3 * i12
    p22 = k2 * i12 + k3 * i22
    num = k1 * m22 - k2 * m12
    den = abs(k1 * m22) + abs(k2 * m12)
    status = 0
    if not den > 0.0 or abs(num) < lp[L_MARGIN] * den:
        status = 1
    kf1, kf2, kf3 = lp[L_KF1], lp[L_KF2], lp[L_KF3]
    beta = lp[L_BETA]
    r11, r12, r22 = -beta * (k1 - kf1), -beta * (k2 - kf2), -beta * (k3 - kf3)
    fa = r11 / (2.0 * p11) if status == 0 else 0.0
    detp = p11 * p22 - p12 * p21
    rhs1 = r12 - p21 * fa
    rhs2 = 0.5 * r22
    fb = (p22 * rhs1 - p12 * rhs2) / detp if status == 0 else 0.0
    cbar = (p21 * rhs1 - p11 * rhs2) / detp if status == 0 else 0.0
    c12 = b_hml * sn * dth
    c22 = lp[L_C22] * dth
    dk1 = -r11
    dk2 = p11 * c12 + p12 * (c22 - cbar) - r12
    dk3 = 2.0 * (p21 * c12 + p22 * (c22 - cbar)) - r22
    l1, l2, gamma = lp[L_L1], lp[L_L2], lp[L_GAMMA]
    e2 = th - thd
    de2 = dth - dthd
    s1 = de1 + l1 * e1
    s2 = de2 + l2 * e2
    qr1d = dxd - l1 * e1
    qr2d = dthd - l2 * e2
    acc1 = ddxd - l1 * de1
    hml_phys, g = lp[L_HML_PHYS], lp[L_G]
    u2 = (
        hml_phys * c * acc1
        + hml_phys * g * sn
        - gamma * hml_phys * c * s1
        + lp[L_J_PHYS] * (gamma * de2 + l2 * dth)
    ) / lp[L_B]
    g2 = -b_hml * g * sn
    thdd = l2 * de2 - (m12 * acc1 + c22 * qr2d - gamma * (m12 * s1 + m22 * s2) + g2 + u2) / m22
    return status, (dk1, dk2, dk3, dthd, thdd, p11, p12, p21, p22, fa, fb, s1, s2, qr1d, qr2d, acc1, u2, m12,
                    i11, i12, i22, c12)  # fmt: skip


@njit(cache=True)
def _radial_kd_scale(
    f1: float, f2: float, f3: float, d1: float, d2: float, d3: float, box_ratio: float, min_det_ratio: float
) -> float:
    """controllers.dla.radial_kd_scale, its min and max Python's."""
    sigma = 1.0
    for f, d in ((f1, d1), (f2, d2), (f3, d3)):
        lim = box_ratio * abs(f)
        if abs(d) > lim:
            sigma = _pmin(sigma, lim / abs(d))
    det_f = f1 * f3 - f2 * f2
    lin = f1 * d3 + f3 * d1 - 2.0 * f2 * d2
    quad = d1 * d3 - d2 * d2
    target = min_det_ratio * det_f
    if det_f + sigma * lin + sigma * sigma * quad >= target:
        return sigma
    c0 = det_f - target
    if quad == 0.0:
        root = -c0 / lin
    else:
        disc = lin * lin - 4.0 * quad * c0
        sq = math.sqrt(_pmax(disc, 0.0))
        ra, rb = (-lin - sq) / (2.0 * quad), (-lin + sq) / (2.0 * quad)
        if ra > 0.0 and rb > 0.0:
            root = _pmin(ra, rb)
        elif ra > 0.0:
            root = ra
        elif rb > 0.0:
            root = rb
        else:
            root = 0.0
    return _pmax(0.0, _pmin(sigma, root))


@njit(cache=True)
def dla_tick(z: FloatArray, lp: FloatArray, out: FloatArray) -> int:
    """One tick of CartDla.command up to the Lemma 2.1 quantities (their norms stay Python's ``hypot``):
    ``z`` = (K_D11, K_D12, K_D22, θ_d, θ̇_d, x, θ, ẋ, θ̇, x_d, ẋ_d, ẍ_d, T); writes ``out`` (the O_*
    entries). Returns 0, or 1 where the reference faults (it is then run to say why)."""
    k1, k2, k3, thd, dthd = z[0], z[1], z[2], z[3], z[4]
    th, dth = z[6], z[8]
    e1 = z[5] - z[9]
    de1 = z[7] - z[10]
    ddxd, dxd, T = z[11], z[10], z[12]
    c, sn = math.cos(th), math.sin(th)
    st, r = _dla_rates(k1, k2, k3, thd, dthd, th, dth, e1, de1, ddxd, dxd, c, sn, lp)
    if st:
        return 1
    dk1, dk2, dk3, _, thdd, p11, p12, p21, p22, fa, fb, s1, s2 = r[:13]
    qr1d, qr2d, acc1, u2, m12, i11, i12, i22, c12 = r[13:]
    gamma, alpha1, l2 = lp[L_GAMMA], lp[L_ALPHA1], lp[L_L2]
    m11 = lp[L_M11]
    u1 = -(p11 * (s1 + p12 * u2) + p21 * (s2 + p22 * u2)) / (p11 * p11 + p21 * p21)
    f1 = fa * s1 + fb * s2
    f2 = -alpha1 * (p11 * s1 + p21 * s2)
    qr2dd = thdd - l2 * (dth - dthd)
    volts = (
        m11 * acc1 + m12 * qr2dd + lp[L_A3] * qr1d + c12 * qr2d - gamma * (m11 * s1 + m12 * s2) + u1 + f1 + f2
    )
    if lp[L_RK4] != 0.0:
        # CartDla._rk4_step: the classic stages b, c, d from (K_D, θ_d, θ̇_d) with the plant state held
        a = (dk1, dk2, dk3, dthd, thdd)
        h = 0.5 * T
        st, rb = _dla_rates(k1 + h * a[0], k2 + h * a[1], k3 + h * a[2], thd + h * a[3], dthd + h * a[4],
                            th, dth, e1, de1, ddxd, dxd, c, sn, lp)  # fmt: skip
        if st:
            return 1
        b = (rb[0], rb[1], rb[2], rb[3], rb[4])
        st, rc = _dla_rates(k1 + h * b[0], k2 + h * b[1], k3 + h * b[2], thd + h * b[3], dthd + h * b[4],
                            th, dth, e1, de1, ddxd, dxd, c, sn, lp)  # fmt: skip
        if st:
            return 1
        cc = (rc[0], rc[1], rc[2], rc[3], rc[4])
        st, rd = _dla_rates(k1 + T * cc[0], k2 + T * cc[1], k3 + T * cc[2], thd + T * cc[3], dthd + T * cc[4],
                            th, dth, e1, de1, ddxd, dxd, c, sn, lp)  # fmt: skip
        if st:
            return 1
        d = (rd[0], rd[1], rd[2], rd[3], rd[4])
        w = T / 6.0
        n1 = k1 + w * (a[0] + 2.0 * b[0] + 2.0 * cc[0] + d[0])
        n2 = k2 + w * (a[1] + 2.0 * b[1] + 2.0 * cc[1] + d[1])
        n3 = k3 + w * (a[2] + 2.0 * b[2] + 2.0 * cc[2] + d[2])
        n4 = thd + w * (a[3] + 2.0 * b[3] + 2.0 * cc[3] + d[3])
        n5 = dthd + w * (a[4] + 2.0 * b[4] + 2.0 * cc[4] + d[4])
    else:
        n1, n2, n3 = k1 + T * dk1, k2 + T * dk2, k3 + T * dk3
        n4, n5 = thd + T * dthd, dthd + T * thdd
    kf1, kf2, kf3 = lp[L_KF1], lp[L_KF2], lp[L_KF3]
    d1, d2, d3 = n1 - kf1, n2 - kf2, n3 - kf3
    if lp[L_ROBUST] != 0.0:
        if not math.isfinite(d1 + d2 + d3):
            return 1
        sigma = _radial_kd_scale(kf1, kf2, kf3, d1, d2, d3, lp[L_BOX], lp[L_DET])
        if sigma < 1.0:
            n1, n2, n3 = kf1 + sigma * d1, kf2 + sigma * d2, kf3 + sigma * d3
    else:
        lim = lp[L_FAULT]
        if (
            abs(d1) > lim * abs(kf1)
            or abs(d2) > lim * _pmax(abs(kf2), 1e-12)
            or abs(d3) > lim * abs(kf3)
            or not (n1 > 0.0 and n1 * n3 - n2 * n2 > 0.0)
        ):
            return 1
    out[O_VOLTS], out[O_N1], out[O_N2], out[O_N3], out[O_N4], out[O_N5] = volts, n1, n2, n3, n4, n5
    out[O_THDD], out[O_S1], out[O_S2], out[O_U1], out[O_U2] = thdd, s1, s2, u1, u2
    out[O_F1], out[O_F2], out[O_P11], out[O_P21] = f1, f2, p11, p21
    out[O_I11], out[O_I12], out[O_I22] = i11, i12, i22
    return 0
