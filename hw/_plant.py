"""The simulator's compiled inner loop: model (5.26) with Karnopp stick-slip friction, RK4, events.

Everything here is nopython numba with scalar arithmetic only, so one call integrates a whole tick
(≈100 internal steps at 400 Hz) without allocating. The Python side (:mod:`hw.sim`) owns the
parameters in one preallocated float64 array laid out by the ``P_*`` indices below.

Friction acts on the cart coordinate. The friction *mode* is part of the state:

- ``MODE_STUCK`` (0): Karnopp sticking, ẋ = 0 and ẍ = 0; the pendulum still swings (row 2 of (5.26)
  with ẍ = 0). The cart breaks away when the force needed to hold it leaves (−F_s⁻, F_s⁺).
- ``MODE_FORWARD`` (+1) / ``MODE_BACKWARD`` (−1): sliding; friction opposes the mode's direction,
  F(v) = s·[F_c + (F_s − F_c)·exp(−(v/v_s)²)] (Stribeck), plus the viscous A3·ẋ of the model.
- ``MODE_FREE`` (2): friction disabled, the plain model.

Inside a mode the right-hand side is smooth, so RK4 keeps its order; mode changes happen at events
located inside the internal step (Illinois regula falsi on the RK4 step length), which is what makes
the result converge as the step shrinks.

Speed: a step is latency-bound, so the kernel avoids what lengthens the chain — libm sines for the
RK4 stages (a Taylor shift of the start's sin/cos instead, refreshed from libm every few steps),
divisions by constant parameters (reciprocals in the parameter array), and per-call array reference
counting (parameters travel as a tuple of floats).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

MODE_BACKWARD = -1
MODE_STUCK = 0
MODE_FORWARD = 1
MODE_FREE = 2

# layout of the parameter array
P_HALF_ML = 0  # m_p l / 2, kg·m
P_GRAVITY = 1  # g, m/s²
P_M11 = 2  # cart row inertia: A1 + A2, or A2 alone on blocks (5.27), kg
P_INERTIA = 3  # J, pendulum inertia about the pivot, kg·m²
P_A3 = 4  # viscous damping A3, N·s/m
P_FORCE = 5  # applied force on the cart row: motor (A4·V) + external, N
P_FC_POS = 6  # Coulomb level sliding forward, N
P_FC_NEG = 7  # Coulomb level sliding backward, N
P_FS_POS = 8  # breakaway level forward, N
P_FS_NEG = 9  # breakaway level backward, N
P_VS = 10  # Stribeck velocity, m/s
P_BAND = 11  # Karnopp stick band, m/s
P_ON_BLOCKS = 12  # 1.0: pendulum locked, cart lifted
P_FRICTION = 13  # 1.0: Coulomb/static friction on (informational: the kernel goes by MODE_FREE)
P_INV_M11 = 14  # 1 / P_M11 (a division costs ~20 multiplications on RK4's critical path)
P_INV_INERTIA = 15  # 1 / J
N_PARAMS = 16

# event kinds
_EV_BAND = 1  # sliding: s·ẋ falls to the stick band
_EV_ZERO = 2  # sliding: ẋ crosses zero
_EV_BREAK_POS = 3  # stuck: holding force reaches +F_s⁺
_EV_BREAK_NEG = 4  # stuck: holding force reaches −F_s⁻

# Inside the kernel the parameters travel as a tuple of floats: an array argument to a non-inlined
# numba function costs a reference-count increment and decrement per call, which doubled the step cost.
Params = tuple[float, ...]

_MAX_EVENTS_PER_STEP = 8
# fused multiply-add only: shortens RK4's dependency chain; no reassociation, NaN/inf semantics kept
_FASTMATH = {"contract"}
_LOCATE_ITERATIONS = 60
_RESYNC_STEPS = 32


@njit(cache=True, fastmath=_FASTMATH)
def _friction_n(v: float, p: Params, mode: int) -> float:
    """Coulomb + Stribeck friction force for a sliding mode (opposes the mode's direction)."""
    r = v / p[P_VS]
    r2 = r * r
    # beyond ~6 Stribeck velocities the exponential is below 1e-16 of the static excess
    stribeck = math.exp(-r2) if r2 < 40.0 else 0.0
    if mode == MODE_FORWARD:
        return p[P_FC_POS] + (p[P_FS_POS] - p[P_FC_POS]) * stribeck
    return -(p[P_FC_NEG] + (p[P_FS_NEG] - p[P_FC_NEG]) * stribeck)


@njit(cache=True, fastmath=_FASTMATH)
def _accel(s: float, c: float, v: float, w: float, p: Params, mode: int) -> tuple[float, float]:
    """(ẍ, θ̈) from (5.26) (or (5.27) on blocks) in a given friction mode; s, c = sin θ, cos θ."""
    if p[P_ON_BLOCKS] != 0.0:
        if mode == MODE_STUCK:
            return 0.0, 0.0
        f = p[P_FORCE] - p[P_A3] * v
        if mode != MODE_FREE:
            f -= _friction_n(v, p, mode)
        return f * p[P_INV_M11], 0.0
    hml = p[P_HALF_ML]
    rhs2 = hml * p[P_GRAVITY] * s  # −G₂
    if mode == MODE_STUCK:
        return 0.0, rhs2 * p[P_INV_INERTIA]
    f = p[P_FORCE] - p[P_A3] * v - hml * s * w * w  # row 1 less C12·θ̇ and C_D·q̇
    if mode != MODE_FREE:
        f -= _friction_n(v, p, mode)
    m11 = p[P_M11]
    m22 = p[P_INERTIA]
    m12 = -hml * c
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    return (m22 * f - m12 * rhs2) * inv_det, (m11 * rhs2 - m12 * f) * inv_det


@njit(cache=True, fastmath=_FASTMATH)
def _sincos_shifted(th: float, s0: float, c0: float, d: float) -> tuple[float, float]:
    """sin and cos of θ + d from those of θ: within one internal step d is tiny, so a short Taylor
    series of sin d and cos d (error below 1e-23 for |d| < 0.01) replaces two libm calls."""
    if abs(d) >= 1e-3:
        return math.sin(th + d), math.cos(th + d)
    d2 = d * d
    # |d| < 1e-3: the omitted terms d⁵/120 and d⁶/720 are below 1e-17; constants as reciprocals
    sd = d - d * d2 * (1.0 / 6.0)
    cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0))
    return s0 * cd + c0 * sd, c0 * cd - s0 * sd


@njit(cache=True, fastmath=_FASTMATH)
def _holding_force_sc(s: float, c: float, w: float, p: Params) -> float:
    """Force static friction must supply to keep the cart at rest (ẍ = ẋ = 0); s, c = sin θ, cos θ.

    Row 1 of (5.26) with ẍ = 0: F_hold = F − M12·θ̈ − C12·θ̇, with θ̈ from row 2 (J θ̈ = m_p g l/2 sin θ).
    """
    if p[P_ON_BLOCKS] != 0.0:
        return p[P_FORCE]
    hml = p[P_HALF_ML]
    thdd = hml * p[P_GRAVITY] * s * p[P_INV_INERTIA]
    return p[P_FORCE] + hml * c * thdd - hml * s * w * w


@njit(cache=True, fastmath=_FASTMATH)
def _holding_force(th: float, w: float, p: Params) -> float:
    """:func:`_holding_force_sc` at the angle θ."""
    return _holding_force_sc(math.sin(th), math.cos(th), w, p)


@njit(cache=True, fastmath=_FASTMATH)
def _rk4_sc(
    x: float, th: float, v: float, w: float, s0: float, c0: float, h: float, p: Params, mode: int
) -> tuple[float, float, float, float, float, float]:
    """One classical Runge-Kutta step of length h in a fixed friction mode.

    Takes sin θ and cos θ of the start and returns those of the end with the new state, so that a
    run of steps needs libm only now and then (see :func:`advance`).
    """
    s2 = s3 = s4 = s1 = s0
    c2 = c3 = c4 = c1 = c0
    on_blocks = p[P_ON_BLOCKS] != 0.0
    a1, b1 = _accel(s0, c0, v, w, p, mode)
    v2 = v + 0.5 * h * a1
    w2 = w + 0.5 * h * b1
    if not on_blocks:
        s2, c2 = _sincos_shifted(th, s0, c0, 0.5 * h * w)
    a2, b2 = _accel(s2, c2, v2, w2, p, mode)
    v3 = v + 0.5 * h * a2
    w3 = w + 0.5 * h * b2
    if not on_blocks:
        s3, c3 = _sincos_shifted(th, s0, c0, 0.5 * h * w2)
    a3, b3 = _accel(s3, c3, v3, w3, p, mode)
    v4 = v + h * a3
    w4 = w + h * b3
    if not on_blocks:
        s4, c4 = _sincos_shifted(th, s0, c0, h * w3)
    a4, b4 = _accel(s4, c4, v4, w4, p, mode)
    k6 = h * (1.0 / 6.0)
    dth = k6 * (w + 2.0 * w2 + 2.0 * w3 + w4)
    if not on_blocks:
        s1, c1 = _sincos_shifted(th, s0, c0, dth)
    return (
        x + k6 * (v + 2.0 * v2 + 2.0 * v3 + v4),
        th + dth,
        v + k6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
        w + k6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
        s1,
        c1,
    )


@njit(cache=True, fastmath=_FASTMATH)
def _rk4(
    x: float, th: float, v: float, w: float, h: float, p: Params, mode: int
) -> tuple[float, float, float, float]:
    """:func:`_rk4_sc` from a state alone (sin and cos from libm)."""
    x1, th1, v1, w1, _, _ = _rk4_sc(x, th, v, w, math.sin(th), math.cos(th), h, p, mode)
    return x1, th1, v1, w1


@njit(cache=True, fastmath=_FASTMATH)
def _event_g(kind: int, th: float, v: float, w: float, p: Params, mode: int) -> float:
    """Event function, oriented so that the event is ``g`` rising through 0."""
    if kind == _EV_BAND:
        return p[P_BAND] - mode * v
    if kind == _EV_ZERO:
        return -mode * v
    fh = _holding_force(th, w, p)
    if kind == _EV_BREAK_POS:
        return fh - p[P_FS_POS]
    return -fh - p[P_FS_NEG]


@njit(cache=True, fastmath=_FASTMATH)
def _locate(
    kind: int,
    x: float,
    th: float,
    v: float,
    w: float,
    h: float,
    p: Params,
    mode: int,
    g_lo: float,
    g_hi: float,
) -> float:
    """Step length τ ∈ (0, h] at which the event function rises through 0 (Illinois method).

    Returns the upper end of the final bracket, so the state at τ is at or just past the event.
    """
    lo = 0.0
    hi = h
    side = 0
    for _ in range(_LOCATE_ITERATIONS):
        tau = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        if not (lo < tau < hi):
            tau = 0.5 * (lo + hi)
        _, th1, v1, w1 = _rk4(x, th, v, w, tau, p, mode)
        g = _event_g(kind, th1, v1, w1, p, mode)
        if g < 0.0:
            lo = tau
            g_lo = g
            if side == -1:
                g_hi *= 0.5
            side = -1
        else:
            hi = tau
            g_hi = g
            if side == 1:
                g_lo *= 0.5
            side = 1
        # the bracket is tight, or g is zero to ~1e-14 m/s or N (an event time good to well below 1 ps)
        if hi - lo <= 1e-15 * h + 1e-18 or abs(g) < 1e-14:
            break
    return hi


@njit(cache=True, fastmath=_FASTMATH)
def _transition(kind: int, th: float, v: float, w: float, p: Params, mode: int) -> tuple[float, int]:
    """(ẋ, mode) just after an event of ``kind``."""
    if kind == _EV_BREAK_POS:
        return v, MODE_FORWARD
    if kind == _EV_BREAK_NEG:
        return v, MODE_BACKWARD
    fh = _holding_force(th, w, p)
    if -p[P_FS_NEG] < fh < p[P_FS_POS]:
        return 0.0, MODE_STUCK  # Karnopp: at rest (or inside the band) and the force is below breakaway
    if kind == _EV_ZERO or mode * v <= 0.0:
        return 0.0, (MODE_FORWARD if fh > 0.0 else MODE_BACKWARD)  # sliding through zero: reverse
    return v, mode  # entered the band with a force above breakaway: keep sliding until ẋ = 0


@njit(cache=True, fastmath=_FASTMATH)
def _substep_events(
    x: float, th: float, v: float, w: float, h: float, p: Params, mode: int
) -> tuple[float, float, float, float, int]:
    """One internal step of length h with stick/slip events located inside it."""
    remaining = h
    for _ in range(_MAX_EVENTS_PER_STEP):
        fh0 = 0.0
        if mode == MODE_STUCK:
            fh0 = _holding_force(th, w, p)
            if fh0 >= p[P_FS_POS]:
                mode = MODE_FORWARD
            elif fh0 <= -p[P_FS_NEG]:
                mode = MODE_BACKWARD
        elif mode * v < 0.0:
            mode = -mode  # defensive: the mode always follows the sign of a nonzero velocity
        x1, th1, v1, w1 = _rk4(x, th, v, w, remaining, p, mode)
        kind = 0
        g0 = 0.0
        g1 = 0.0
        if mode == MODE_STUCK:
            fh1 = _holding_force(th1, w1, p)
            if fh1 >= p[P_FS_POS]:
                kind = _EV_BREAK_POS
                g0 = fh0 - p[P_FS_POS]
                g1 = fh1 - p[P_FS_POS]
            elif fh1 <= -p[P_FS_NEG]:
                kind = _EV_BREAK_NEG
                g0 = -fh0 - p[P_FS_NEG]
                g1 = -fh1 - p[P_FS_NEG]
        else:
            kind = _EV_BAND if mode * v > p[P_BAND] else _EV_ZERO
            g0 = _event_g(kind, th, v, w, p, mode)
            g1 = _event_g(kind, th1, v1, w1, p, mode)
            if g1 < 0.0:
                kind = 0
        if kind == 0:
            return x1, th1, v1, w1, mode
        tau = 0.0  # g0 >= 0: the event function was already at its threshold at the start
        if g0 < 0.0:
            tau = _locate(kind, x, th, v, w, remaining, p, mode, g0, g1)
            x, th, v, w = _rk4(x, th, v, w, tau, p, mode)
        remaining -= tau
        v, mode = _transition(kind, th, v, w, p, mode)
        if remaining <= 0.0:
            return x, th, v, w, mode
    x, th, v, w = _rk4(x, th, v, w, remaining, p, mode)
    return x, th, v, w, mode


@njit(cache=True, fastmath=_FASTMATH)
def _params(a: NDArray[np.float64]) -> Params:
    return (
        a[0],
        a[1],
        a[2],
        a[3],
        a[4],
        a[5],
        a[6],
        a[7],
        a[8],
        a[9],
        a[10],
        a[11],
        a[12],
        a[13],
        a[14],
        a[15],
    )


@njit(cache=True, fastmath=_FASTMATH)
def holding_force_n(th: float, w: float, params: NDArray[np.float64]) -> float:
    """The holding force of :func:`_holding_force` for a parameter array (for tests and tools)."""
    return _holding_force(th, w, _params(params))


@njit(cache=True, fastmath=_FASTMATH)
def advance(
    y: NDArray[np.float64], params: NDArray[np.float64], mode: int, duration_s: float, n_steps: int
) -> int:
    """Integrate the state ``y`` = (x, θ, ẋ, θ̇) in place over ``duration_s`` in ``n_steps`` equal steps.

    The applied force (``params[P_FORCE]``) is held constant (zero-order hold). Returns the friction
    mode at the end.
    """
    p = _params(params)
    x = y[0]
    th = y[1]
    v = y[2]
    w = y[3]
    if n_steps > 0:
        h = duration_s / n_steps
        fs_pos = p[P_FS_POS]
        fs_neg = p[P_FS_NEG]
        band = p[P_BAND]
        # sin θ and cos θ travel from step to step by the Taylor shift the RK4 stages use, and come
        # fresh from libm every _RESYNC_STEPS steps and after any event, so rounding cannot pile up
        s = math.sin(th)
        c = math.cos(th)
        since_sync = 0
        if mode == MODE_FREE:
            for _ in range(n_steps):
                if since_sync == _RESYNC_STEPS:
                    s = math.sin(th)
                    c = math.cos(th)
                    since_sync = 0
                since_sync += 1
                x, th, v, w, s, c = _rk4_sc(x, th, v, w, s, c, h, p, mode)
        else:
            # Fast path: a step without an event is one RK4 step plus a threshold test; a step in
            # which something happens is redone by _substep_events, which locates the event.
            fh = _holding_force_sc(s, c, w, p) if mode == MODE_STUCK else 0.0
            for _ in range(n_steps):
                if since_sync == _RESYNC_STEPS:
                    s = math.sin(th)
                    c = math.cos(th)
                    since_sync = 0
                since_sync += 1
                if mode == MODE_STUCK:
                    if -fs_neg < fh < fs_pos:
                        _, th1, _, w1, s1, c1 = _rk4_sc(x, th, v, w, s, c, h, p, mode)
                        fh1 = _holding_force_sc(s1, c1, w1, p)
                        if -fs_neg < fh1 < fs_pos:
                            th, w, s, c, fh = th1, w1, s1, c1, fh1
                            continue
                elif mode * v > band:
                    x1, th1, v1, w1, s1, c1 = _rk4_sc(x, th, v, w, s, c, h, p, mode)
                    if mode * v1 > band:
                        x, th, v, w, s, c = x1, th1, v1, w1, s1, c1
                        continue
                elif mode * v >= 0.0:
                    x1, th1, v1, w1, s1, c1 = _rk4_sc(x, th, v, w, s, c, h, p, mode)
                    if mode * v1 > 0.0:
                        x, th, v, w, s, c = x1, th1, v1, w1, s1, c1
                        continue
                x, th, v, w, mode = _substep_events(x, th, v, w, h, p, mode)
                s = math.sin(th)
                c = math.cos(th)
                since_sync = 0
                if mode == MODE_STUCK:
                    fh = _holding_force_sc(s, c, w, p)
    y[0] = x
    y[1] = th
    y[2] = v
    y[3] = w
    return mode


def initial_mode(velocity_mps: float, friction_on: bool) -> int:
    """The friction mode of a state: stuck at rest, sliding in the direction of a nonzero velocity."""
    if not friction_on:
        return MODE_FREE
    if velocity_mps > 0.0:
        return MODE_FORWARD
    if velocity_mps < 0.0:
        return MODE_BACKWARD
    return MODE_STUCK


def warm_up() -> float:
    """Compile (or load from the on-disk cache) the kernel; returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    y = np.zeros(4)
    p = np.zeros(N_PARAMS)
    p[P_HALF_ML] = 0.2
    p[P_GRAVITY] = 9.8
    p[P_M11] = 13.0
    p[P_INERTIA] = 0.1
    p[P_INV_M11] = 1.0 / 13.0
    p[P_INV_INERTIA] = 10.0
    p[P_VS] = 0.01
    p[P_FRICTION] = 1.0
    advance(y, p, MODE_STUCK, 1e-3, 2)
    holding_force_n(0.0, 0.0, p)
    return time.perf_counter() - t0
