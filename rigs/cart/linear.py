"""The cart's LQR: a discrete LQR gain on (x, θ, ẋ, θ̇) for the model linearised about upright and
discretised at the tick period, behind the appendix's linear-feedback interface
(:class:`controllers.linear.LinearFeedback`). It records no DLA quantities.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from controllers.linear import LinearFeedback
from controllers.model import FloatArray
from controllers.observer import discretize
from labd.core.errors import ConfigError
from rigs.cart.model import CartPendulumModel


def lqr_gain(model: CartPendulumModel, q_diag: Sequence[float], r: float, period_s: float) -> np.ndarray:
    """Discrete LQR gain K (1 × 4, state order x, θ, ẋ, θ̇) for u = −K x on the ZOH model."""
    if len(q_diag) != 4 or min(q_diag) < 0:
        raise ConfigError(f"lqr.q_diag {list(q_diag)} needs 4 non-negative weights on (x, θ, ẋ, θ̇)")
    a, b = model.linearized()
    a_d, b_d = discretize(a, b, period_s)
    qm = np.diag(np.asarray(q_diag, dtype=float))
    rm = np.array([[float(r)]])
    import scipy.linalg  # at design time, not with the module (see controllers.observer.discretize)

    try:
        p = scipy.linalg.solve_discrete_are(a_d, b_d, qm, rm)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise ConfigError(f"LQR design failed for q_diag {list(q_diag)}, r {r}: {err}") from err
    k: np.ndarray = np.linalg.solve(rm + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
    return k


class LqrFeedback(LinearFeedback):
    """u = −K (x − x_d, θ, ẋ − ẋ_d, θ̇) with K from :func:`lqr_gain`."""

    name = "lqr"

    def __init__(self, model: CartPendulumModel, q_diag: Sequence[float], r: float, period_s: float) -> None:
        k = lqr_gain(model, q_diag, r, period_s)[0]
        self.k_x_th_dx_dth = tuple(float(v) for v in k)
        super().__init__((-k[0], -k[2], -k[1], -k[3]))

    def design_products(self) -> dict[str, FloatArray]:
        """The build-time result the tick reads (controllers.design): K in (x, θ, ẋ, θ̇) order."""
        return {"k": np.array([self.k_x_th_dx_dth])}

    def use_design(self, products: Mapping[str, FloatArray]) -> None:
        """Run on a recorded K (controllers.design) instead of this machine's DARE."""
        k = [float(v) for v in products["k"][0]]
        self.k_x_th_dx_dth = tuple(k)
        self.gains = (-k[0], -k[2], -k[1], -k[3])
