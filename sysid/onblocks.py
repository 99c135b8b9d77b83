"""The on-blocks drive model with friction, integrated exactly under the loop's zero-order hold.

On blocks the pendulum is locked and the cart lifted, so (5.27) plus Coulomb friction is

    A2·ẍ + A3·ẋ + F_c(sign ẋ)·sign(ẋ) = A4·V,

with the cart held at rest while |A4·V| is below the breakaway level. The loop holds each tick's
voltage until the next tick, so within a tick the equation is linear with constant input and has a
closed form; the only events are velocity zero crossings, found exactly. That makes the model cheap
and exact enough to fit encoder *positions* directly (no finite-difference velocities).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class DriveParams:
    """Drive parameters on blocks, SI units; ``static_*`` default to the Coulomb levels."""

    a2_kg: float
    a3_ns_per_m: float
    a4_n_per_v: float
    coulomb_pos_n: float = 0.0
    coulomb_neg_n: float = 0.0
    static_pos_n: float | None = None
    static_neg_n: float | None = None


@njit(cache=True)
def _advance(
    x: float,
    v: float,
    volts: float,
    dt: float,
    a2: float,
    a3: float,
    a4: float,
    fc_pos: float,
    fc_neg: float,
    fs_pos: float,
    fs_neg: float,
) -> tuple[float, float]:  # pragma: no cover - compiled
    tau = a2 / a3
    remaining = dt
    force = a4 * volts
    for _ in range(4):  # at most: slide, stop, break away the other way, slide
        if remaining <= 0.0:
            break
        if v == 0.0:
            if force > fs_pos:
                s = 1.0
            elif force < -fs_neg:
                s = -1.0
            else:
                break  # stuck for the rest of the tick
        else:
            s = 1.0 if v > 0.0 else -1.0
        fc = fc_pos if s > 0.0 else fc_neg
        v_inf = (force - s * fc) / a3  # the velocity this slide tends to
        t_stop = math.inf
        if s * v_inf < 0.0:  # decelerating through zero: the time it reaches v = 0
            t_stop = tau * math.log((v - v_inf) / (-v_inf))
        h = remaining if t_stop >= remaining else t_stop
        e = math.exp(-h / tau)
        x += v_inf * h + (v - v_inf) * tau * (1.0 - e)
        v = v_inf + (v - v_inf) * e if t_stop >= remaining else 0.0
        remaining -= h
    return x, v


@njit(cache=True)
def _simulate(
    t_s: FloatArray,
    volts: FloatArray,
    x0: float,
    v0: float,
    a2: float,
    a3: float,
    a4: float,
    fc_pos: float,
    fc_neg: float,
    fs_pos: float,
    fs_neg: float,
) -> tuple[FloatArray, FloatArray]:  # pragma: no cover - compiled
    n = t_s.shape[0]
    xs = np.empty(n)
    vs = np.empty(n)
    x = x0
    v = v0
    xs[0] = x
    vs[0] = v
    for k in range(n - 1):
        x, v = _advance(x, v, volts[k], t_s[k + 1] - t_s[k], a2, a3, a4, fc_pos, fc_neg, fs_pos, fs_neg)
        xs[k + 1] = x
        vs[k + 1] = v
    return xs, vs


def simulate_on_blocks(
    t_s: FloatArray, volts: FloatArray, params: DriveParams, *, x0_m: float = 0.0, v0_mps: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """Positions and velocities at the sample times ``t_s`` when ``volts[k]`` is held over [t_k, t_k+1).

    (5.27) with Coulomb friction per direction and sticking below the breakaway level.
    """
    p = params
    if not (p.a2_kg > 0 and p.a3_ns_per_m > 0 and p.a4_n_per_v > 0):
        raise ValueError(
            f"on-blocks model needs A2, A3, A4 > 0, got {p.a2_kg}, {p.a3_ns_per_m}, {p.a4_n_per_v}"
        )
    fs_pos = p.coulomb_pos_n if p.static_pos_n is None else max(p.static_pos_n, p.coulomb_pos_n)
    fs_neg = p.coulomb_neg_n if p.static_neg_n is None else max(p.static_neg_n, p.coulomb_neg_n)
    return _simulate(
        np.ascontiguousarray(t_s, dtype=np.float64),
        np.ascontiguousarray(volts, dtype=np.float64),
        float(x0_m),
        float(v0_mps),
        p.a2_kg,
        p.a3_ns_per_m,
        p.a4_n_per_v,
        max(p.coulomb_pos_n, 0.0),
        max(p.coulomb_neg_n, 0.0),
        fs_pos,
        fs_neg,
    )


def drive_from_vector(p: FloatArray, a4: float, *, has_pos: bool, has_neg: bool) -> DriveParams:
    """The fitted parameter vector (A2, A3, [F_c+], [F_c−], …) as DriveParams; A4 is not fitted."""
    fc = iter(p[2:])
    return DriveParams(
        float(p[0]),
        float(p[1]),
        a4,
        float(next(fc)) if has_pos else 0.0,
        float(next(fc)) if has_neg else 0.0,
    )
