"""The built-in LQR written as a plugin: the same design and the same arithmetic, so it tracks
bit-identically to ``controller.kind = "lqr"``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg
from pydantic import BaseModel, Field

from controllers.plugin import ControllerPlugin, RigInfo


class LqrParams(BaseModel):
    model_config = {"extra": "forbid"}

    q_diag: list[float] = Field(
        [2500.0, 100.0, 0.0, 0.0], description="weights on the state (positions, then rates)"
    )
    r: float = Field(1.0, gt=0, description="weight on input units²")


def zoh(a: np.ndarray, b: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation by one matrix exponential."""
    n, m = a.shape[0], b.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = a, b
    e = scipy.linalg.expm(aug * period_s)
    return e[:n, :n], e[:n, n:]


class LqrPlugin(ControllerPlugin):
    name = "lqr-plugin"
    title = "the discrete LQR on the rig's linearisation, as a plugin"
    Params = LqrParams

    def __init__(self, rig: RigInfo, params: LqrParams) -> None:
        super().__init__(rig, params)
        if len(params.q_diag) != 2 * rig.n:
            raise ValueError(f"q_diag needs {2 * rig.n} weights (positions, then rates)")
        a_d, b_d = zoh(rig.a, rig.b, rig.period_s)
        qm = np.diag(np.asarray(params.q_diag, dtype=float))
        rm = params.r * np.eye(rig.m)
        p = scipy.linalg.solve_discrete_are(a_d, b_d, qm, rm)
        k = np.linalg.solve(rm + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
        self.gains = -k
        # the input that holds the rig at rest at the desired position (the ball's weight on the beam):
        # the acceleration rows of A x + B u vanish there; none needed on the carts
        n, spec = rig.n, list(rig.specified)
        cols = rig.a[n:, spec]
        self.hold = np.linalg.lstsq(rig.b[n:], -cols, rcond=None)[0] if np.any(cols) else None
        # a one-input, two-axis rig in plain floats, summed in the order (x, ẋ, θ, θ̇)
        self.cart = (rig.n, rig.m) == (2, 1)
        g = self.gains[0]
        self.g = (float(g[0]), float(g[2]), float(g[1]), float(g[3])) if self.cart else ()

    def command(self, t_s: float, q: Sequence[float], dq: Sequence[float], desired: tuple) -> list[float]:
        pos, vel, _ = desired
        if self.cart and self.rig.specified == (0,):
            g = self.g
            return [g[0] * (q[0] - pos[0]) + g[1] * (dq[0] - vel[0]) + g[2] * q[1] + g[3] * dq[1]]
        n = self.rig.n
        e = np.concatenate([np.asarray(q, dtype=float), np.asarray(dq, dtype=float)])
        for j, i in enumerate(self.rig.specified):
            e[i] -= pos[j]
            e[n + i] -= vel[j]
        u = [float(v) for v in self.gains @ e]
        if self.hold is None:
            return u
        return [float(v) for v in np.asarray(u) + self.hold @ np.asarray(pos, dtype=float)]
