"""The feed-forward controller of Chapter 4: the torques (4.1) asks for along the path, no feedback."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from controllers.base import Controller, Desired
from labd.core.errors import ConfigError
from rigs.base import FloatArray, RigModel
from rigs.rolling_wheel.path import FigureEightPath


class WheelFeedForward:
    """τ = [M q̈_d + C q̇_d + C_D q̇_d + G]_(ψ, θ) at the desired state (inverse dynamics of (4.1)).

    The φ row of (4.1) holds along the path by construction of θ_d (scheme 1), so these two torques
    roll the model wheel exactly along the figure eight; any disturbance is never corrected.
    """

    name = "feedforward"

    def __init__(self, rig: RigModel, path: FigureEightPath) -> None:
        self.rig, self.path = rig, path

    def torques(self, t_s: float) -> FloatArray:
        """(τ₁, τ₂) N·m at t_s."""
        q_d, dq_d, ddq_d = self.path.sample(t_s)
        return self.inverse_dynamics(q_d, dq_d, ddq_d)[:2]

    def inverse_dynamics(self, q: FloatArray, dq: FloatArray, ddq: FloatArray) -> FloatArray:
        """All three generalised forces M q̈ + (C + C_D) q̇ + G of (4.1); the φ entry is 0 along the path."""
        rig = self.rig
        return (
            rig.mass_matrix(q) @ ddq
            + (rig.coriolis_matrix(q, dq) + rig.damping_matrix()) @ dq
            + rig.gravity_vector(q)
        )


class FeedForwardController(Controller):
    """The feed-forward as a control law: the path's torques at the desired state, whatever the wheel does."""

    name = "feedforward"

    def __init__(self, rig: RigModel, path: FigureEightPath) -> None:
        if rig.desired_mode != "none":
            raise ConfigError(
                "controller.kind: 'feedforward' needs θ_d from inverse dynamics "
                '(rig.plant.theta_desired = "inverse-dynamics"), not from the law'
            )
        self.ff = WheelFeedForward(rig, path)

    def reset(self) -> None:
        """No state: the torques follow from the desired history alone."""

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        tau = self.ff.inverse_dynamics(np.asarray(desired[0]), np.asarray(desired[1]), np.asarray(desired[2]))
        return [float(tau[0]), float(tau[1])]
