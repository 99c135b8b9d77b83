"""The generic DLA law (controllers.dla) as one compiled tick, for any rig with model kernels: a template.

The same steps, in the same order, as :meth:`controllers.dla.DlaLaw._evaluate` and ``step`` (which stay
the readable reference; tests hold the two to 1e-12): the rig's M, C, G and u₂ come in as compiled
functions (:class:`controllers.model_kernels.ModelKernels`), everything else is plain float arrays.
Small products are written as loops (a BLAS call costs more than a 3 × 3 product, and loops never
warn about layouts); factorisations (inverse, solves, eigenvalues, SVD) are LAPACK's, as numpy's are.

This module is a template: ``mass``, ``coriolis``, ``gravity`` and ``u2_fn`` below are placeholders that
:func:`controllers.kernel_build.bind` rebinds to a rig's compiled functions in a generated copy of this
source (a file in the kernel cache, never in the source tree), so numba sees them as fixed globals: a
static call, cached on disk like any other (a compiled function handed to another as an argument is
neither cacheable nor cheap to call from Python). Only the copies' functions are called.

A fault is not raised in here: each function returns a status code and the value that caused it, and
the caller raises :class:`labd.core.errors.ControllerFault` with the reference's message.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from controllers.model import FloatArray

OK = 0
FAULT_PIVOT = 1  # near the (2.19) singularity: info = the pivot ratio
FAULT_LOWER = 2  # the lower rows of (2.2) lose the unspecified axes: info = the coefficient / σ_min
FAULT_NONFINITE_KD = 3  # the K_D step is not finite
FAULT_BAND = 4  # thesis variant: K_D left the eigenvalue band
FAULT_RUNAWAY = 5  # thesis variant: K_D left the box
FAULT_NONFINITE = 6  # a command, K_D or the desired state is not finite

MODE_ACCELERATION, MODE_VELOCITY, MODE_NONE = 0, 1, 2

# the rig's functions (controllers.model_kernels signatures), bound in each generated copy
mass: Any = None
coriolis: Any = None
gravity: Any = None
u2_fn: Any = None
MODE_CODES = {"acceleration": MODE_ACCELERATION, "velocity": MODE_VELOCITY, "none": MODE_NONE}


# --- small dense algebra --------------------------------------------------------------------------------
@njit(cache=True)
def _mm(a: FloatArray, b: FloatArray) -> FloatArray:
    n, k, m = a.shape[0], a.shape[1], b.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for r in range(k):
                acc += a[i, r] * b[r, j]
            out[i, j] = acc
    return out


@njit(cache=True)
def _mv(a: FloatArray, x: Any) -> FloatArray:
    n, k = a.shape
    out = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for r in range(k):
            acc += a[i, r] * x[r]
        out[i] = acc
    return out


@njit(cache=True)
def _dot(x: FloatArray, y: FloatArray) -> float:
    acc = 0.0
    for i in range(x.shape[0]):
        acc += x[i] * y[i]
    return acc


@njit(cache=True)
def _rows(a: FloatArray, rows: Any) -> FloatArray:
    out = np.empty((rows.shape[0], a.shape[1]))
    for i in range(rows.shape[0]):
        out[i, :] = a[rows[i], :]
    return out


@njit(cache=True)
def _block(a: FloatArray, rows: Any, cols: Any) -> FloatArray:
    out = np.empty((rows.shape[0], cols.shape[0]))
    for i in range(rows.shape[0]):
        for j in range(cols.shape[0]):
            out[i, j] = a[rows[i], cols[j]]
    return out


@njit(cache=True)
def _sv2(a: FloatArray) -> tuple[float, float]:
    """(σ_min, σ_max) of a 2 × 2 matrix in closed form (controllers.dla._singular_values_2x2)."""
    f2 = a[0, 0] ** 2 + a[0, 1] ** 2 + a[1, 0] ** 2 + a[1, 1] ** 2
    det = abs(a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0])
    smax = math.sqrt(0.5 * (f2 + math.sqrt(max(f2 * f2 - 4.0 * det * det, 0.0))))
    return (det / smax if smax > 0 else 0.0), smax


@njit(cache=True)
def pivot_ratio(kd: FloatArray, minv: FloatArray, m: int) -> float:
    """σ_min(P₁₁)/σ_max(|K_D,1:| |M⁻¹_:1|) (DlaLaw._pivot_ratio)."""
    n = kd.shape[0]
    if m == 1:
        num = 0.0
        den = 0.0
        for j in range(n):
            num += kd[0, j] * minv[j, 0]
            den += abs(kd[0, j]) * abs(minv[j, 0])
        return abs(num) / den if den > 0 else 0.0
    p11 = _mm(np.ascontiguousarray(kd[:m, :]), np.ascontiguousarray(minv[:, :m]))
    scale = _mm(np.abs(kd[:m, :]), np.abs(minv[:, :m]))
    if m == 2:
        smax = _sv2(scale)[1]
        smin = _sv2(p11)[0]
    else:
        smax = np.linalg.svd(scale)[1][0]
        smin = np.linalg.svd(p11)[1][-1]
    return smin / smax if smax > 0 else 0.0


@njit(cache=True)
def _solve_lower(a: FloatArray, rhs: FloatArray) -> tuple[int, float, Any]:
    """(status, coefficient or σ_min, −a⁻¹ rhs) as DlaLaw._solve_lower."""
    k = a.shape[0]
    if k == 1:
        a00 = a[0, 0]
        out = np.empty(1)
        if abs(a00) > 1e-12 * max(1.0, abs(rhs[0])):
            out[0] = -rhs[0] / a00
            return OK, 0.0, out
        out[0] = 0.0
        return FAULT_LOWER, a00, out
    sv = np.linalg.svd(a)[1]
    if not (sv[-1] > 1e-12 * max(1.0, np.max(np.abs(rhs))) and math.isfinite(sv[0])):
        return FAULT_LOWER, sv[-1], np.zeros(k)
    return OK, 0.0, -np.linalg.solve(a, rhs)


# --- one evaluation of the law (DlaLaw._evaluate) -------------------------------------------------------
@njit(cache=True)
def _fault_out(status: int, info: float, n: int, m: int) -> tuple[Any, ...]:
    """evaluate's tuple for a fault: the status, its value, zeros elsewhere."""
    z = np.zeros(n)
    zz = np.zeros((n, n))
    return (status, info, np.zeros(m), zz, z, z, z, z, np.zeros(m), np.zeros(n - m), np.zeros(m),
            np.zeros(m), np.zeros((m, n)), zz, zz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # fmt: skip


@njit(cache=True)
def evaluate(
    p_model: FloatArray,
    damping: FloatArray,
    law: tuple[Any, ...],
    kd: FloatArray,
    q_d_u: FloatArray,
    dq_d_u: FloatArray,
    q: FloatArray,
    dq: FloatArray,
    q_d_s: FloatArray,
    dq_d_s: FloatArray,
    ddq_d_s: FloatArray,
    period_s: float,
    rates_only: bool = False,
) -> tuple[Any, ...]:
    """(status, info, τ/b, then DlaStep's fields from kd_dot on); ``law``: DlaLaw's compiled constants.

    ``rates_only``: an integrator stage, which reads only the status, K̇_D and the desired history: the
    command and the Lemma 2.1 bound (two eigenvalue problems, a solve) are left at zero, not computed."""
    (
        m, b, kdf, lam, gamma, alpha1, beta, mode, spec, unspec, lower,
        lin, n_eq, n_unk, exact, n_f, c_rows, c_cols, eq_rows, eq_cols, margin, bound_theta,
    ) = law  # fmt: skip
    n = q.shape[0]
    mm = mass(q, p_model) / b
    cc = coriolis(q, dq, p_model) / b
    cd = damping / b
    gg = gravity(q, p_model) / b
    minv = np.linalg.inv(mm)
    ratio = pivot_ratio(kd, minv, m)
    if not ratio >= margin:
        return _fault_out(FAULT_PIVOT, ratio, n, m)
    # (2.8), (2.19)
    p = _mm(kd, minv)
    a = _mv(lin, p.ravel()).reshape((n_eq, n_unk))
    dkd = kd - kdf
    r = np.empty(n_eq)
    for i in range(n_eq):
        r[i] = -beta * dkd[eq_rows[i], eq_cols[i]]
    at = a.T.copy()
    z = np.linalg.solve(a, r) if exact else _mv(at, np.linalg.solve(_mm(a, at), r))
    res = _mv(a, z) - r
    residual = math.sqrt(_dot(res, res))
    f1m = z[:n_f].copy().reshape((m, n))
    cbar = np.zeros((n, n))
    for k in range(c_rows.shape[0]):
        cbar[c_rows[k], c_cols[k]] = z[n_f + k]
        cbar[c_cols[k], c_rows[k]] = z[n_f + k]
    cm = cc - cbar
    # (2.20)
    pcm = _mm(p, cm)
    kd_dot = pcm + pcm.T + beta * dkd
    q_d = np.empty(n)
    dq_d = np.empty(n)
    ddq_d = np.zeros(n)
    for j in range(spec.shape[0]):
        q_d[spec[j]] = q_d_s[j]
        dq_d[spec[j]] = dq_d_s[j]
        ddq_d[spec[j]] = ddq_d_s[j]
    for j in range(unspec.shape[0]):
        q_d[unspec[j]] = q_d_u[j]
        dq_d[unspec[j]] = dq_d_u[j]
    e = q - q_d
    ccd = cc + cd
    mm_l = _rows(mm, lower)
    ccd_l = _rows(ccd, lower)
    gg_l = np.empty(lower.shape[0])
    for i in range(lower.shape[0]):
        gg_l[i] = gg[lower[i]]
    if mode == MODE_VELOCITY:
        u2 = u2_fn(q, dq, q_d, dq_d, ddq_d, lam, gamma, p_model) / b
        v_prev = dq_d_u
        for j in range(unspec.shape[0]):
            dq_d[unspec[j]] = 0.0
            ddq_d[unspec[j]] = -v_prev[j] / period_s
        de0 = dq - dq_d
        dq_r0 = dq_d - lam * e
        ddq_r0 = ddq_d - lam * de0
        s0 = dq - dq_r0
        rows0 = (_mv(mm_l, ddq_r0) + _mv(ccd_l, dq_r0) - gamma * _mv(mm_l, s0) + gg_l) + u2
        mlu = _block(mm, lower, unspec)
        ccd_lu = _block(ccd, lower, unspec)
        a_v = np.empty_like(mlu)
        for i in range(mlu.shape[0]):
            for j in range(mlu.shape[1]):
                a_v[i, j] = mlu[i, j] * (1.0 / period_s + lam[unspec[j]]) + ccd_lu[i, j] + gamma * mlu[i, j]
        status, info, v = _solve_lower(a_v, rows0)
        if status != OK:
            return _fault_out(status, info, n, m)
        for j in range(unspec.shape[0]):
            dq_d[unspec[j]] = v[j]
            ddq_d[unspec[j]] = (v[j] - v_prev[j]) / period_s
    else:
        u2 = u2_fn(q, dq, q_d, dq_d, ddq_d, lam, gamma, p_model) / b
    de = dq - dq_d
    s = de + lam * e
    dq_r = dq_d - lam * e
    if mode == MODE_ACCELERATION:
        a0 = ddq_d - lam * de
        rest = _mv(mm_l, a0) + (_mv(ccd_l, dq_r) - gamma * _mv(mm_l, s) + gg_l) + u2
        status, info, acc_u = _solve_lower(_block(mm, lower, unspec), rest)
        if status != OK:
            return _fault_out(status, info, n, m)
        for j in range(unspec.shape[0]):
            ddq_d[unspec[j]] = acc_u[j]
    if rates_only:
        zm = np.zeros(m)
        return (OK, 0.0, zm, kd_dot, q_d, dq_d, ddq_d, s, zm, u2, zm, zm, f1m, cbar, cbar, 0.0, 0.0, 0.0,
                0.0, 0.0, ratio, residual)  # fmt: skip
    ddq_r = ddq_d - lam * de
    p1 = np.ascontiguousarray(p[:, :m])
    p2 = np.ascontiguousarray(p[:, m:])
    w = s + _mv(p2, u2)
    p1t = p1.T.copy()
    u1: Any
    if m == 1:
        u1 = np.empty(1)
        u1[0] = -_dot(p1[:, 0].copy(), w) / _dot(p1[:, 0].copy(), p1[:, 0].copy())
    else:
        u1 = -np.linalg.solve(_mm(p1t, p1), _mv(p1t, w))
    f1 = _mv(f1m, s)
    f2 = -alpha1 * _mv(p1t, s)
    ms = _mv(mm, s)
    mm_u = np.ascontiguousarray(mm[:m, :])
    ccd_u = np.ascontiguousarray(ccd[:m, :])
    tau = (_mv(mm_u, ddq_r) + _mv(ccd_u, dq_r) + gg[:m] - gamma * ms[:m]) + u1 + f1 + f2
    pd = _mm(p, cd + gamma * mm)
    kv = alpha1 * _mm(p1, p1t) + 0.5 * (pd + pd.T)
    eig_kd = np.linalg.eigvalsh(kd)
    c1, c2 = eig_kd[0], eig_kd[-1]
    c3 = np.linalg.eigvalsh(kv)[0]
    uu = np.empty(n)
    uu[:m] = u1
    uu[m:] = u2
    mu = _mv(minv, uu)
    delta = math.sqrt(_dot(mu, mu))
    bound = c2 / c3 * math.sqrt(c2 / c1) * delta / bound_theta if c3 > 0 and c1 > 0 else 0.0
    return (OK, 0.0, tau, kd_dot, q_d, dq_d, ddq_d, s, u1, u2, f1, f2, f1m, cbar, kv, c1, c2, c3, delta,
            bound, ratio, residual)  # fmt: skip


# --- K_D's guard (DlaLaw._bound) ------------------------------------------------------------------------
@njit(cache=True)
def _in_band(k: FloatArray, lo: float, hi: float) -> bool:
    eig = np.linalg.eigvalsh(k)
    return eig[0] >= lo and eig[-1] <= hi


@njit(cache=True)
def _band_scale(kdf: FloatArray, dev: FloatArray, lo: float, hi: float) -> float:
    if _in_band(kdf + dev, lo, hi):
        return 1.0
    a, c = 0.0, 1.0
    for _ in range(50):
        mid = 0.5 * (a + c)
        if _in_band(kdf + mid * dev, lo, hi):
            a = mid
        else:
            c = mid
    return a


@njit(cache=True)
def _radial_scale(kdf: FloatArray, dev: FloatArray, box_ratio: float, min_det_ratio: float) -> float:
    """controllers.dla.radial_kd_scale on K_D's (11, 12, 22) entries."""
    kf = (kdf[0, 0], kdf[0, 1], kdf[1, 1])
    dv = (dev[0, 0], dev[0, 1], dev[1, 1])
    sigma = 1.0
    for i in range(3):
        lim = box_ratio * abs(kf[i])
        if abs(dv[i]) > lim:
            sigma = min(sigma, lim / abs(dv[i]))
    f1, f2, f3 = kf
    d1, d2, d3 = dv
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
        sq = math.sqrt(max(disc, 0.0))
        root = math.inf
        for cand in ((-lin - sq) / (2.0 * quad), (-lin + sq) / (2.0 * quad)):
            if cand > 0.0 and cand < root:
                root = cand
        if root == math.inf:
            root = 0.0
    return max(0.0, min(sigma, root))


@njit(cache=True)
def _det_ok(k: FloatArray, target: float) -> bool:
    return np.linalg.det(k) >= target and np.linalg.eigvalsh(k)[0] > 0


@njit(cache=True)
def _generic_scale(kdf: FloatArray, dev: FloatArray, box_ratio: float, min_det_ratio: float) -> float:
    n = kdf.shape[0]
    sigma = 1.0
    for i in range(n):
        for j in range(n):
            lim = box_ratio * abs(kdf[i, j])
            if abs(dev[i, j]) > lim:
                sigma = min(sigma, lim / abs(dev[i, j]))
    target = min_det_ratio * np.linalg.det(kdf)
    if _det_ok(kdf + sigma * dev, target):
        return sigma
    a, c = 0.0, sigma
    for _ in range(60):
        mid = 0.5 * (a + c)
        if _det_ok(kdf + mid * dev, target):
            a = mid
        else:
            c = mid
    return a


@njit(cache=True)
def bound_kd(kd_next: FloatArray, guard: tuple[Any, ...]) -> tuple[int, FloatArray]:
    """(status, guarded K_D); ``guard`` = (K_Df, robust, band, box ratio, det ratio, fault ratio, lo, hi)."""
    kdf, robust, band, box_ratio, min_det_ratio, fault_ratio, lo, hi = guard
    dev = kd_next - kdf
    if not np.all(np.isfinite(dev)):
        return FAULT_NONFINITE_KD, kd_next
    n = kdf.shape[0]
    if robust:
        if band:
            sigma = _band_scale(kdf, dev, lo, hi)
        elif n == 2:
            sigma = _radial_scale(kdf, dev, box_ratio, min_det_ratio)
        else:
            sigma = _generic_scale(kdf, dev, box_ratio, min_det_ratio)
        return OK, (kd_next if sigma >= 1.0 else kdf + sigma * dev)
    if band:
        if not _in_band(kd_next, lo, hi):
            return FAULT_BAND, kd_next
        return OK, kd_next
    for i in range(n):
        for j in range(n):
            if abs(dev[i, j]) > fault_ratio * max(abs(kdf[i, j]), 1e-12):
                return FAULT_RUNAWAY, kd_next
    if np.linalg.eigvalsh(kd_next)[0] <= 0:
        return FAULT_RUNAWAY, kd_next
    return OK, kd_next


# --- one tick (DlaLaw.step) -----------------------------------------------------------------------------
@njit(cache=True)
def _stage(
    p_model: FloatArray, damping: FloatArray,
    law: tuple[Any, ...], z0: FloatArray, z1: FloatArray, z2: FloatArray, q: FloatArray, dq: FloatArray,
    qs: FloatArray, dqs: FloatArray, ddqs: FloatArray, period_s: float,
) -> tuple[int, float, FloatArray, FloatArray, FloatArray]:  # fmt: skip
    """d/dt of (K_D, q_d,U, q̇_d,U) at controller state z (DlaLaw._rates)."""
    out = evaluate(p_model, damping, law, z0, z1, z2, q, dq, qs, dqs, ddqs,
                   period_s, True)  # fmt: skip
    unspec = law[9]
    k = unspec.shape[0]
    dqd_u = np.empty(k)
    ddqd_u = np.empty(k)
    for j in range(k):
        dqd_u[j] = out[5][unspec[j]]
        ddqd_u[j] = out[6][unspec[j]]
    if law[7] == MODE_VELOCITY:
        return out[0], out[1], out[3], dqd_u, np.zeros(k)
    return out[0], out[1], out[3], z2.copy(), ddqd_u


@njit(cache=True)
def step(
    p_model: FloatArray,
    damping: FloatArray,
    law: tuple[Any, ...],
    guard: tuple[Any, ...],
    rk4: bool,
    kd: FloatArray,
    q_d_u: FloatArray,
    dq_d_u: FloatArray,
    q: FloatArray,
    dq: FloatArray,
    qs: FloatArray,
    dqs: FloatArray,
    ddqs: FloatArray,
    period_s: float,
) -> tuple[Any, ...]:
    """Evaluate, then advance (K_D, q_d,U, q̇_d,U) one tick: (evaluate's tuple, K_D', q_d,U', q̇_d,U')."""
    out = evaluate(p_model, damping, law, kd, q_d_u, dq_d_u, q, dq, qs, dqs,
                   ddqs, period_s)  # fmt: skip
    if out[0] != OK:
        return out, kd, q_d_u, dq_d_u
    T = period_s
    unspec = law[9]
    velocity = law[7] == MODE_VELOCITY
    k = unspec.shape[0]
    k1a = out[3]
    k1b = np.empty(k)
    k1c = np.empty(k)
    for j in range(k):
        k1b[j] = out[5][unspec[j]]
        k1c[j] = 0.0 if velocity else out[6][unspec[j]]
    if rk4:
        za, zb, zc = kd + 0.5 * T * k1a, q_d_u + 0.5 * T * k1b, dq_d_u + 0.5 * T * k1c
        st, info, k2a, k2b, k2c = _stage(p_model, damping, law, za, zb,
                                         dq_d_u if velocity else zc, q, dq, qs, dqs, ddqs, T)  # fmt: skip
        if st != OK:
            return (st, info) + out[2:], kd, q_d_u, dq_d_u  # noqa: RUF005 (numba: no starred tuples)
        za, zb, zc = kd + 0.5 * T * k2a, q_d_u + 0.5 * T * k2b, dq_d_u + 0.5 * T * k2c
        st, info, k3a, k3b, k3c = _stage(p_model, damping, law, za, zb,
                                         dq_d_u if velocity else zc, q, dq, qs, dqs, ddqs, T)  # fmt: skip
        if st != OK:
            return (st, info) + out[2:], kd, q_d_u, dq_d_u  # noqa: RUF005 (numba: no starred tuples)
        za, zb, zc = kd + T * k3a, q_d_u + T * k3b, dq_d_u + T * k3c
        st, info, k4a, k4b, k4c = _stage(p_model, damping, law, za, zb,
                                         dq_d_u if velocity else zc, q, dq, qs, dqs, ddqs, T)  # fmt: skip
        if st != OK:
            return (st, info) + out[2:], kd, q_d_u, dq_d_u  # noqa: RUF005 (numba: no starred tuples)
        na = kd + T / 6.0 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
        nb = q_d_u + T / 6.0 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
        nc = dq_d_u + T / 6.0 * (k1c + 2.0 * k2c + 2.0 * k3c + k4c)
    else:
        na = kd + T * k1a
        nb = q_d_u + T * k1b
        nc = dq_d_u + T * k1c
    if velocity:
        nc = k1b.copy()  # kept for next tick's backward difference
    st, kd_next = bound_kd(na, guard)
    if st != OK:
        return (st, 0.0) + out[2:], kd_next, q_d_u, dq_d_u  # noqa: RUF005
    finite = (
        np.all(np.isfinite(out[2]))
        and np.all(np.isfinite(kd_next))
        and np.all(np.isfinite(nb))
        and np.all(np.isfinite(nc))
        and math.isfinite(out[19])
    )
    if not finite:
        return (FAULT_NONFINITE, 0.0) + out[2:], kd, q_d_u, dq_d_u  # noqa: RUF005 (numba: no starred tuples)
    return out, kd_next, nb, nc


@njit(cache=True)
def record_block(out: tuple[Any, ...], kd: FloatArray, b: float) -> FloatArray:
    """The control record from the desired history to the Lemma 2.1 bound (controllers.base.ControlLayout
    order; u₁, u₂, F₁, F₂ in generalised-force units), as DlaController writes it; ``kd`` the K_D used."""
    q_d, dq_d, ddq_d, s = out[4], out[5], out[6], out[7]
    u1, u2, f1, f2 = out[8], out[9], out[10], out[11]
    n, m = q_d.shape[0], u1.shape[0]
    blk = np.empty(3 * n + n * (n + 1) // 2 + n + 3 * m + (n - m) + 6)
    k = 0
    for i in range(n):
        blk[k], blk[k + 1], blk[k + 2] = q_d[i], dq_d[i], ddq_d[i]
        k += 3
    for i in range(n):
        for j in range(i, n):
            blk[k] = kd[i, j]
            k += 1
    acc = 0.0
    for i in range(n):
        blk[k] = s[i]
        acc += s[i] * s[i]
        k += 1
    for vec in (u1, u2, f1, f2):
        for i in range(vec.shape[0]):
            blk[k] = vec[i] * b
            k += 1
    blk[k] = math.sqrt(acc)
    blk[k + 1], blk[k + 2], blk[k + 3], blk[k + 4], blk[k + 5] = out[15], out[16], out[17], out[18], out[19]
    return blk


@njit(cache=True)
def tick(
    p_model: FloatArray, damping: FloatArray, kdf: FloatArray, lam: FloatArray, lin: FloatArray,
    fc: FloatArray, dims: Any, spec: Any, unspec: Any, lower: Any, c_rows: Any, c_cols: Any, eq_rows: Any,
    eq_cols: Any, kd: FloatArray, q_d_u: FloatArray, dq_d_u: FloatArray, q: FloatArray, dq: FloatArray,
    qs: FloatArray, dqs: FloatArray, ddqs: FloatArray, period_s: float, b: float,
) -> tuple[Any, ...]:  # fmt: skip
    """One tick from flat arrays (cheap to pass from Python): (status, info, τ/b, the record block from
    the desired history to the bound, K_D', q_d,U', q̇_d,U', the (2.19) residual).

    ``fc`` = (γ, α₁, β, margin, θ, box ratio, det ratio, fault ratio, band low, band high), ``dims`` =
    (m, mode, n_eq, n_unk, exact, n_f, robust, band, rk4)."""
    law = (dims[0], b, kdf, lam, fc[0], fc[1], fc[2], dims[1], spec, unspec, lower, lin, dims[2], dims[3],
           dims[4] != 0, dims[5], c_rows, c_cols, eq_rows, eq_cols, fc[3], fc[4])  # fmt: skip
    guard = (kdf, dims[6] != 0, dims[7] != 0, fc[5], fc[6], fc[7], fc[8], fc[9])
    out, kd_next, nb, nc = step(p_model, damping, law, guard, dims[8] != 0, kd, q_d_u, dq_d_u, q, dq, qs, dqs,
                                ddqs, period_s)  # fmt: skip
    return out[0], out[1], out[2], record_block(out, kd, b), kd_next, nb, nc, out[21]


@njit(cache=True)
def tick_into(
    p_model: FloatArray, damping: FloatArray, kdf: FloatArray, lam: FloatArray, lin: FloatArray,
    fc: FloatArray, dims: Any, spec: Any, unspec: Any, lower: Any, c_rows: Any, c_cols: Any, eq_rows: Any,
    eq_cols: Any, kd: FloatArray, q_d_u: FloatArray, dq_d_u: FloatArray, x: FloatArray, period_s: float,
    b: float, command: FloatArray, block: FloatArray,
) -> tuple[int, float, float]:  # fmt: skip
    """:func:`tick` for the loop: (q, q̇, and the specified axes' q_d, q̇_d, q̈_d) packed in one array
    ``x`` (one conversion from the loop's floats instead of five), the command and the record block
    written into ``command`` and ``block`` and, when the tick succeeded, the advanced (K_D, q_d,U,
    q̇_d,U) into ``kd``, ``q_d_u`` and ``dq_d_u`` (handing five new arrays back to Python costs about
    as much as a third of the tick's arithmetic). Returns (status, info, the (2.19) residual)."""
    n, k = kd.shape[0], spec.shape[0]
    q, dq = x[:n].copy(), x[n : 2 * n].copy()
    s = 2 * n
    qs, dqs, ddqs = x[s : s + k].copy(), x[s + k : s + 2 * k].copy(), x[s + 2 * k :].copy()
    status, info, cmd, blk, kd_next, nb, nc, residual = tick(
        p_model, damping, kdf, lam, lin, fc, dims, spec, unspec, lower, c_rows, c_cols, eq_rows, eq_cols,
        kd, q_d_u, dq_d_u, q, dq, qs, dqs, ddqs, period_s, b,
    )  # fmt: skip
    if status == OK:
        command[:] = cmd
        block[:] = blk
        kd[:, :] = kd_next
        q_d_u[:] = nb
        dq_d_u[:] = nc
    return status, info, residual


@njit(cache=True)
def tick_packed(
    consts: FloatArray, ints: Any, kd: FloatArray, q_d_u: FloatArray, dq_d_u: FloatArray, x: FloatArray,
    period_s: float, b: float, out: FloatArray,
) -> tuple[int, float, float]:  # fmt: skip
    """:func:`tick_into` with the law's constants in two flat arrays (:func:`pack`) and the command and
    the record block in one: numba unboxes each array argument at every call (about 0.1 µs each), and
    the constants are fourteen of them. The same arrays, as views, so the same bits."""
    n, n_p, n_lin, n_c = ints[0], ints[1], ints[2], ints[3]
    n_e, n_s, n_u, n_l = ints[4], ints[5], ints[6], ints[7]
    o = 0
    p_model = consts[o : o + n_p]
    o += n_p
    damping = consts[o : o + n * n].reshape((n, n))
    o += n * n
    kdf = consts[o : o + n * n].reshape((n, n))
    o += n * n
    lam = consts[o : o + n]
    o += n
    lin = consts[o : o + n_lin * n * n].reshape((n_lin, n * n))
    o += n_lin * n * n
    fc = consts[o : o + 10]
    i = 8
    dims = ints[i : i + 9]
    i += 9
    spec = ints[i : i + n_s]
    i += n_s
    unspec = ints[i : i + n_u]
    i += n_u
    lower = ints[i : i + n_l]
    i += n_l
    c_rows = ints[i : i + n_c]
    i += n_c
    c_cols = ints[i : i + n_c]
    i += n_c
    eq_rows = ints[i : i + n_e]
    i += n_e
    eq_cols = ints[i : i + n_e]
    m = dims[0]
    return tick_into(
        p_model, damping, kdf, lam, lin, fc, dims, spec, unspec, lower, c_rows, c_cols, eq_rows, eq_cols,
        kd, q_d_u, dq_d_u, x, period_s, b, out[:m], out[m:],
    )  # fmt: skip


def pack(args: tuple[Any, ...]) -> tuple[FloatArray, Any]:
    """The law's fourteen constant arrays (DlaLaw's ``_args``, in :func:`tick`'s order) as
    :func:`tick_packed`'s two: the floats end to end, the integers after a header of the lengths."""
    p_model, damping, kdf, lam, lin, fc, dims, spec, unspec, lower, c_rows, c_cols, eq_rows, eq_cols = args
    n = kdf.shape[0]
    assert lin.shape[1] == n * n and fc.shape == (10,) and dims.shape == (9,)
    consts = np.concatenate([p_model, damping.ravel(), kdf.ravel(), lam, lin.ravel(), fc]).astype(float)
    header = [n, p_model.shape[0], lin.shape[0], c_rows.shape[0], eq_rows.shape[0], spec.shape[0],
              unspec.shape[0], lower.shape[0]]  # fmt: skip
    ints = np.concatenate(
        [np.array(header, dtype=np.int64), dims, spec, unspec, lower, c_rows, c_cols, eq_rows, eq_cols]
    ).astype(np.int64)
    return consts, ints


@njit(cache=True)
def full(
    p_model: FloatArray, damping: FloatArray, kdf: FloatArray, lam: FloatArray, lin: FloatArray,
    fc: FloatArray, dims: Any, spec: Any, unspec: Any, lower: Any, c_rows: Any, c_cols: Any, eq_rows: Any,
    eq_cols: Any, kd: FloatArray, q_d_u: FloatArray, dq_d_u: FloatArray, q: FloatArray, dq: FloatArray,
    qs: FloatArray, dqs: FloatArray, ddqs: FloatArray, period_s: float, b: float,
) -> tuple[Any, ...]:  # fmt: skip
    """:func:`tick` returning everything the evaluation computed (DlaStep's fields), for the reference's
    ``step``: (evaluate's tuple, K_D', q_d,U', q̇_d,U')."""
    law = (dims[0], b, kdf, lam, fc[0], fc[1], fc[2], dims[1], spec, unspec, lower, lin, dims[2], dims[3],
           dims[4] != 0, dims[5], c_rows, c_cols, eq_rows, eq_cols, fc[3], fc[4])  # fmt: skip
    guard = (kdf, dims[6] != 0, dims[7] != 0, fc[5], fc[6], fc[7], fc[8], fc[9])
    return step(p_model, damping, law, guard, dims[8] != 0, kd, q_d_u, dq_d_u, q, dq, qs, dqs, ddqs, period_s)
