"""The wheel's contact point (x, y), auxiliary states of (4.1): ẋ = R cos φ ψ̇, ẏ = R sin φ ψ̇ (4.2)–(4.3)."""

from __future__ import annotations

import numpy as np

from rigs.base import FloatArray


def contact_velocity(q: FloatArray, dq: FloatArray, wheel_radius_m: float) -> FloatArray:
    """(ẋ, ẏ) m/s of the contact point for q = (ψ, θ, φ), q̇ (4.2)–(4.3)."""
    speed = wheel_radius_m * dq[0]
    return np.array([speed * np.cos(q[2]), speed * np.sin(q[2])])


def integrate_contact_xy(
    t_s: FloatArray,
    q: FloatArray,
    dq: FloatArray,
    wheel_radius_m: float,
    xy0: tuple[float, float] = (0.0, 0.0),
) -> FloatArray:
    """(x, y) at each sample (rows of q, q̇ at times t_s) by the trapezoidal rule from xy0.

    For a logged run; a simulation should carry (x, y) as states and integrate
    :func:`contact_velocity` with the plant instead (it is then exact to the integrator's order).
    """
    t = np.asarray(t_s, dtype=float)
    speed = wheel_radius_m * np.asarray(dq, dtype=float)[:, 0]
    phi = np.asarray(q, dtype=float)[:, 2]
    vel = np.stack([speed * np.cos(phi), speed * np.sin(phi)], axis=1)
    steps = 0.5 * (vel[1:] + vel[:-1]) * np.diff(t)[:, None]
    out = np.empty((len(t), 2))
    out[0] = xy0
    out[1:] = np.asarray(xy0) + np.cumsum(steps, axis=0)
    return out
