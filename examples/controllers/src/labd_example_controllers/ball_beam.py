"""Pole placement on the ball and beam's linearisation (discrete poles from continuous ones)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.signal
from pydantic import BaseModel, Field

from controllers.plugin import ControllerPlugin, RigInfo
from labd_example_controllers.lqr import zoh


class PoleParams(BaseModel):
    model_config = {"extra": "forbid"}

    poles: list[float] = Field(
        [-2.0, -2.5, -3.0, -3.5], description="1/s: continuous-time closed-loop poles, all < 0"
    )


class BallBeamPoles(ControllerPlugin):
    name = "ball-beam-poles"
    title = "pole placement on the linearised ball and beam"
    Params = PoleParams
    rigs = ("ball-beam",)

    def __init__(self, rig: RigInfo, params: PoleParams) -> None:
        super().__init__(rig, params)
        a_d, b_d = zoh(rig.a, rig.b, rig.period_s)
        z = np.exp(np.asarray(params.poles) * rig.period_s)
        self.k = scipy.signal.place_poles(a_d, b_d, z).gain_matrix
        # the torque that holds the ball at rest at r_d (its weight on the beam, m g r_d): where the
        # acceleration rows of A x + B u vanish
        n, spec = rig.n, list(rig.specified)
        self.hold = np.linalg.lstsq(rig.b[n:], -rig.a[n:, spec], rcond=None)[0]

    def command(self, t_s: float, q: Sequence[float], dq: Sequence[float], desired: tuple) -> list[float]:
        n = self.rig.n
        e = np.concatenate([np.asarray(q, dtype=float), np.asarray(dq, dtype=float)])
        pos, vel, _ = desired
        for j, i in enumerate(self.rig.specified):
            e[i] -= pos[j]
            e[n + i] -= vel[j]
        return [float(v) for v in self.hold @ np.asarray(pos, dtype=float) - self.k @ e]
