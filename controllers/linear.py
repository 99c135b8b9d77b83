"""The baselines behind the same interface: the appendix's linear state feedback and an LQR, for any rig.

They act on the tracking error and declare one record group, their gain terms (``<input>_term_<state>``,
K_jk·e_k in input units, states in (q, q̇) order: the command is their sum); no DLA quantities. The LQR
is designed on the rig's model linearised about its operating point, discretised at the tick period; the
cart's own LQR on (x, θ, ẋ, θ̇) is :mod:`rigs.cart.linear`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from controllers.base import GAIN_TERMS, CartController, ControlLayout, Controller, Desired
from controllers.model import FloatArray
from controllers.observer import discretize
from labd.core.errors import ConfigError


class LinearFeedback(CartController):
    """V = g·(x − x_d, ẋ − ẋ_d, θ, θ̇); the appendix's gains are (10.5502, 15.7776, −100.3822, −31.3320)."""

    name = "linear"
    record = GAIN_TERMS

    def __init__(self, gains_x_dx_th_dth: Sequence[float]) -> None:
        if len(gains_x_dx_th_dth) != 4:
            raise ConfigError(f"linear gains need 4 values (x, ẋ, θ, θ̇), got {list(gains_x_dx_th_dth)}")
        self.gains = tuple(float(g) for g in gains_x_dx_th_dth)
        self._term = ControlLayout(2, 1, record=GAIN_TERMS).terms[0]

    def reset(self) -> None:
        """No internal state."""

    def unrecorded(self) -> Controller:
        self.record = ()  # the gain terms are written only while it declares them
        return self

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
        t_x = g[0] * (cart_position_m - x_d_m)
        t_dx = g[1] * (cart_velocity_mps - dx_d_mps)
        t_th = g[2] * pendulum_angle_rad
        t_dth = g[3] * pendulum_rate_radps
        if self.record:  # the terms in (x, θ, ẋ, θ̇) order; the sum in the order it has always had
            i = self._term
            record[i], record[i + 1], record[i + 2], record[i + 3] = t_x, t_th, t_dx, t_dth
        return t_x + t_dx + t_th + t_dth


class StateFeedback(Controller):
    """u = K·(q − q_d, q̇ − q̇_d) for any rig (m × 2n gains); unspecified axes are held at 0.

    The generic form of the appendix's linear feedback; :class:`LqrStateFeedback` designs K.
    """

    name = "linear"
    record = GAIN_TERMS

    def __init__(self, gains: np.ndarray, specified: Sequence[int]) -> None:
        self.gains = np.atleast_2d(np.asarray(gains, dtype=float))
        self.specified = tuple(specified)
        self.n = self.gains.shape[1] // 2
        terms = ControlLayout(self.n, self.gains.shape[0], record=GAIN_TERMS).terms
        self._terms = slice(terms[0], terms[-1] + 1)

    def reset(self) -> None:
        """No internal state."""

    def unrecorded(self) -> Controller:
        self.record = ()  # the gain terms are written only while it declares them
        return self

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        e = np.concatenate([np.asarray(q, dtype=float), np.asarray(dq, dtype=float)])
        pos, vel, _ = desired
        for j, i in enumerate(self.specified):
            e[i] -= pos[j]
            e[self.n + i] -= vel[j]
        if self.record:
            record[self._terms] = (self.gains * e).ravel().tolist()
        return [float(v) for v in self.gains @ e]


def holding_gain(a: np.ndarray, b: np.ndarray, n: int, specified: Sequence[int]) -> np.ndarray | None:
    """N (m × specified) with u = N q_d the input that holds the linearised rig at rest at q_d, or None
    when none is needed (every such column of A is zero: the cart holds anywhere at 0 V).

    At rest the acceleration rows of ẋ = A x + B u vanish: A_qq q_d + B_q u = 0, solved in least squares.
    The ball and beam needs it: the ball's weight at r_d twists the beam by m g r_d, which u = −K e alone
    leaves to a standing error of m g r_d / K_r (6 cm on the shipped trajectory).
    """
    cols = a[n:, list(specified)]
    if not np.any(cols):
        return None
    hold, *_ = np.linalg.lstsq(b[n:], -cols, rcond=None)
    return np.asarray(hold, dtype=float)


class LqrStateFeedback(StateFeedback):
    """u = N q_d − K e with K the discrete LQR gain on the rig linearised about its operating point and
    N the input that holds it at the desired position (:func:`holding_gain`; none on most rigs)."""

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
        self.hold = holding_gain(np.asarray(a, dtype=float), np.asarray(b, dtype=float), self.n, specified)

    def update(
        self, q: Sequence[float], dq: Sequence[float], desired: Desired, period_s: float, record: list[float]
    ) -> list[float]:
        u = super().update(q, dq, desired, period_s, record)
        if self.hold is None:
            return u
        return [float(v) for v in np.asarray(u) + self.hold @ np.asarray(desired[0], dtype=float)]

    def design_products(self) -> dict[str, FloatArray]:
        """The build-time result the tick reads (controllers.design): the gains −K (and N if any)."""
        out = {"gains": self.gains}
        if self.hold is not None:
            out["hold"] = self.hold
        return out

    def use_design(self, products: Mapping[str, FloatArray]) -> None:
        """Run on recorded gains (controllers.design) instead of this machine's DARE."""
        self.gains = np.array(products["gains"], dtype=float)
        if "hold" in products:
            self.hold = np.array(products["hold"], dtype=float)
