"""A closed loop for rig tests: the true plant (2.1) by RK4 under a zero-order-held command, the law
at a fixed rate on exact states. Not the labd loop (no clock, no I/O): the physics the tests check."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rigs.base import FloatArray, RigModel

Law = Callable[[float, FloatArray, FloatArray], FloatArray]  # (t, q, q̇) → command, input units
Disturbance = Callable[[float], FloatArray]  # t → generalised force added to B u (n entries)
Auxiliary = Callable[[FloatArray, FloatArray], FloatArray]  # (q, q̇) → d/dt of auxiliary states


@dataclass
class ClosedLoop:
    t_s: FloatArray
    q: FloatArray  # ticks × n, at each tick (before the law acts)
    dq: FloatArray
    u: FloatArray  # ticks × m
    aux: FloatArray  # ticks × k auxiliary states (e.g. the contact point)
    extra: list[object] = field(default_factory=list)


def run(
    plant: RigModel,
    law: Law,
    q0: FloatArray,
    dq0: FloatArray,
    duration_s: float,
    rate_hz: float,
    substeps: int = 1,
    disturbance: Disturbance | None = None,
    auxiliary: Auxiliary | None = None,
    aux0: FloatArray | None = None,
) -> ClosedLoop:
    n = plant.n
    ticks = round(duration_s * rate_hz)
    period = 1.0 / rate_hz
    h = period / substeps
    bmat = plant.input_matrix()
    k = 0 if aux0 is None else len(aux0)
    x = np.concatenate([np.asarray(q0, float), np.asarray(dq0, float), np.zeros(k) if aux0 is None else aux0])
    ts = np.arange(ticks) * period
    qs, dqs = np.empty((ticks, n)), np.empty((ticks, n))
    us, auxs = np.empty((ticks, plant.m)), np.empty((ticks, k))

    def rates(t: float, z: FloatArray, force: FloatArray) -> FloatArray:
        qq, vv = z[:n], z[n : 2 * n]
        f = force if disturbance is None else force + disturbance(t)
        out = np.concatenate([vv, plant.accelerations(qq, vv, f)])
        if auxiliary is not None:
            out = np.concatenate([out, auxiliary(qq, vv)])
        return out

    for i, t in enumerate(ts):
        qs[i], dqs[i], auxs[i] = x[:n], x[n : 2 * n], x[2 * n :]
        u = np.atleast_1d(np.asarray(law(float(t), x[:n].copy(), x[n : 2 * n].copy()), float))
        us[i] = u
        force = bmat @ u
        for j in range(substeps):
            tt = float(t) + j * h
            k1 = rates(tt, x, force)
            k2 = rates(tt + 0.5 * h, x + 0.5 * h * k1, force)
            k3 = rates(tt + 0.5 * h, x + 0.5 * h * k2, force)
            k4 = rates(tt + h, x + h * k3, force)
            x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ClosedLoop(ts, qs, dqs, us, auxs)
