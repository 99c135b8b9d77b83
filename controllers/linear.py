"""The baselines behind the same interface: the appendix's linear state feedback and an LQR, for any rig.

They act on the tracking error and record no DLA quantities (those fields stay 0). The LQR is designed
on the rig's model linearised about its operating point, discretised at the tick period; the cart's own
LQR on (x, θ, ẋ, θ̇) is :mod:`rigs.cart.linear`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from controllers.base import CartController, Controller, Desired
from controllers.model import FloatArray
from controllers.observer import discretize
from labd.core.errors import ConfigError


class LinearFeedback(CartController):
    """V = g·(x − x_d, ẋ − ẋ_d, θ, θ̇); the appendix's gains are (10.5502, 15.7776, −100.3822, −31.3320)."""

    name = "linear"

    def __init__(self, gains_x_dx_th_dth: Sequence[float]) -> None:
        if len(gains_x_dx_th_dth) != 4:
            raise ConfigError(f"linear gains need 4 values (x, ẋ, θ, θ̇), got {list(gains_x_dx_th_dth)}")
        self.gains = tuple(float(g) for g in gains_x_dx_th_dth)

    def reset(self) -> None:
        """No internal state."""

    def command(
        self,
        cart_position_m: float,
        pendulum_angle_rad: float,
        cart_velocity_mps: float,
        pendulum_rate_radps: float,
        x_d_m: float,
        dx_d_mps: float,
        ddx_d_mps2: float,
        period_s: float,
        record: list[float],
    ) -> float:
        g = self.gains
        return (
            g[0] * (cart_position_m - x_d_m)
            + g[1] * (cart_velocity_mps - dx_d_mps)
            + g[2] * pendulum_angle_rad
            + g[3] * pendulum_rate_radps
        )


class StateFeedback(Controller):
    """u = K·(q − q_d, q̇ − q̇_d) for any rig (m × 2n gains); unspecified axes are held at 0.

    The generic form of the appendix's linear feedback; :class:`LqrStateFeedback` designs K.
    """

    name = "linear"

    def __init__(self, gains: np.ndarray, specified: Sequence[int]) -> None:
        self.gains = np.atleast_2d(np.asarray(gains, dtype=float))
        self.specified = tuple(specified)
        self.n = self.gains.shape[1] // 2

    def reset(self) -> None:
        """No internal state."""

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        e = np.concatenate([np.asarray(q, dtype=float), np.asarray(dq, dtype=float)])
        pos, vel, _ = desired
        for j, i in enumerate(self.specified):
            e[i] -= pos[j]
            e[self.n + i] -= vel[j]
        return [float(v) for v in self.gains @ e]


class LqrStateFeedback(StateFeedback):
    """u = −K e with K the discrete LQR gain on the rig linearised about its operating point."""

    name = "lqr"

    def __init__(
        self,
        a: np.ndarray,
        b: np.ndarray,
        q_diag: Sequence[float],
        r: float,
        period_s: float,
        specified: Sequence[int],
    ) -> None:
        a_d, b_d = discretize(a, b, period_s)
        qm = np.diag(np.asarray(q_diag, dtype=float))
        rm = float(r) * np.eye(b.shape[1])
        import scipy.linalg  # at design time, not with the module (see controllers.observer.discretize)

        try:
            p = scipy.linalg.solve_discrete_are(a_d, b_d, qm, rm)
        except (np.linalg.LinAlgError, ValueError) as err:
            raise ConfigError(
                f"controller.lqr: the design failed for q_diag {list(q_diag)}, r {r}: {err}"
            ) from err
        k = np.linalg.solve(rm + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
        super().__init__(-k, specified)

    def design_products(self) -> dict[str, FloatArray]:
        """The build-time result the tick reads (controllers.design): the gains −K."""
        return {"gains": self.gains}

    def use_design(self, products: Mapping[str, FloatArray]) -> None:
        """Run on recorded gains (controllers.design) instead of this machine's DARE."""
        self.gains = np.array(products["gains"], dtype=float)
