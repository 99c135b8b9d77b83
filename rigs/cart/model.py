"""The cart-pendulum model of thesis (5.26), its on-blocks reduction (5.27) and the Chapter 3 variant.

One object serves the simulator, the observer and the control laws. Coordinates q = (x, θ): cart
position (m) and pendulum angle from upright (rad, positive leans the pendulum towards -x, (5.19)).
State vectors are ordered (x, θ, ẋ, θ̇). The input u is DAQ volts (A4 folds in the amplifier gain) or,
for the Chapter 3 ideal cart, newtons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from controllers.model import FloatArray
from rigs.cart.config import PlantParams


@dataclass(frozen=True, slots=True)
class CartPendulumParams:
    """Physical constants of (5.26), SI units."""

    pendulum_mass_kg: float  # m_p
    pendulum_length_m: float  # l
    gravity_mps2: float  # g
    a1_kg: float  # A1
    a2_kg: float  # A2 (5.29)
    a3_ns_per_m: float  # A3 (5.30)
    a4_n_per_v: float  # A4 (5.31) × amplifier gain
    pendulum_inertia_kgm2: float  # J = m_p l²/3 for a uniform rod (5.3)

    @classmethod
    def from_config(cls, p: PlantParams) -> CartPendulumParams:
        inertia = p.pendulum_inertia_kgm2
        if inertia is None:
            inertia = p.pendulum_mass_kg * p.pendulum_length_m**2 / 3.0
        return cls(
            pendulum_mass_kg=p.pendulum_mass_kg,
            pendulum_length_m=p.pendulum_length_m,
            gravity_mps2=p.gravity_mps2,
            a1_kg=p.a1_kg,
            a2_kg=p.a2_kg,
            a3_ns_per_m=p.a3_ns_per_m,
            a4_n_per_v=p.a4_n_per_v,
            pendulum_inertia_kgm2=inertia,
        )

    @property
    def cart_mass_kg(self) -> float:
        """M[0,0] of (5.26): A1 + A2."""
        return self.a1_kg + self.a2_kg

    @property
    def half_ml(self) -> float:
        """m_p l / 2, the coupling coefficient that appears throughout (5.26)."""
        return 0.5 * self.pendulum_mass_kg * self.pendulum_length_m


class CartPendulumModel:
    """Model (5.26) in the form (2.1), with ``dynamics(t, x, u)`` for ``scipy.integrate.solve_ivp``.

    ``coriolis="appendix"`` adds the entry C[1,1] = m_p l² θ̇/3 that the appendix code's derivation
    carries (docs/thesis.md); it is not physical and exists only to compare term by term with the appendix.
    """

    n = 2
    m = 1

    def __init__(
        self, params: CartPendulumParams, coriolis: Literal["physical", "appendix"] = "physical"
    ) -> None:
        self.params = params
        self.coriolis = coriolis

    @classmethod
    def from_config(
        cls, p: PlantParams, coriolis: Literal["physical", "appendix"] = "physical"
    ) -> CartPendulumModel:
        return cls(CartPendulumParams.from_config(p), coriolis)

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        p = self.params
        c = -p.half_ml * math.cos(q[1])
        return np.array([[p.cart_mass_kg, c], [c, p.pendulum_inertia_kgm2]])

    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        p = self.params
        c12 = p.half_ml * math.sin(q[1]) * dq[1]
        c22 = 0.0
        if self.coriolis == "appendix":
            c22 = p.pendulum_mass_kg * p.pendulum_length_m**2 * dq[1] / 3.0
        return np.array([[0.0, c12], [0.0, c22]])

    def damping_matrix(self) -> FloatArray:
        return np.array([[self.params.a3_ns_per_m, 0.0], [0.0, 0.0]])

    def gravity_vector(self, q: FloatArray) -> FloatArray:
        p = self.params
        return np.array([0.0, -p.half_ml * p.gravity_mps2 * math.sin(q[1])])

    def input_matrix(self) -> FloatArray:
        """B of (2.1) for this rig: u (volts or newtons) enters the cart row only."""
        return np.array([[self.params.a4_n_per_v], [0.0]])

    def accelerations(self, q: FloatArray, dq: FloatArray, force_n: float) -> FloatArray:
        """q̈ from (5.26) for a generalised force ``force_n`` on the cart row (always physical C)."""
        p = self.params
        s, c = math.sin(q[1]), math.cos(q[1])
        m11, m12, m22 = p.cart_mass_kg, -p.half_ml * c, p.pendulum_inertia_kgm2
        rhs1 = force_n - p.a3_ns_per_m * dq[0] - p.half_ml * s * dq[1] * dq[1]
        rhs2 = p.half_ml * p.gravity_mps2 * s
        det = m11 * m22 - m12 * m12
        return np.array([(m22 * rhs1 - m12 * rhs2) / det, (m11 * rhs2 - m12 * rhs1) / det])

    def dynamics(self, t: float, x: FloatArray, u: float) -> FloatArray:
        """dx/dt of the state (x, θ, ẋ, θ̇) under input u (volts or newtons), no friction."""
        ddq = self.accelerations(x[:2], x[2:], self.params.a4_n_per_v * u)
        return np.array([x[2], x[3], ddq[0], ddq[1]])

    def on_blocks_dynamics(self, t: float, x: FloatArray, u: float) -> FloatArray:
        """(5.27): A2 ẍ + A3 ẋ = A4 V with the pendulum locked and the cart lifted; x = (x, ẋ)."""
        p = self.params
        if p.a2_kg <= 0:
            raise ValueError("on-blocks dynamics need a2_kg > 0 (drive inertia)")
        return np.array([x[1], (p.a4_n_per_v * u - p.a3_ns_per_m * x[1]) / p.a2_kg])

    def energy_j(self, x: FloatArray) -> float:
        """Kinetic plus potential energy ½ q̇ᵀ M q̇ + m_p g (l/2) cos θ (upright is the maximum)."""
        dq = x[2:]
        kinetic = 0.5 * float(dq @ self.mass_matrix(x[:2]) @ dq)
        return kinetic + self.params.half_ml * self.params.gravity_mps2 * math.cos(x[1])

    def linearized(self) -> tuple[FloatArray, FloatArray]:
        """(A, B) of ẋ = A x + B u about the upright equilibrium, state (x, θ, ẋ, θ̇)."""
        p = self.params
        m11, m12, m22 = p.cart_mass_kg, -p.half_ml, p.pendulum_inertia_kgm2
        minv = np.linalg.inv(np.array([[m11, m12], [m12, m22]]))
        stiffness = np.array([[0.0, 0.0], [0.0, -p.half_ml * p.gravity_mps2]])  # ∂G/∂q at upright
        damping = self.damping_matrix()
        a = np.zeros((4, 4))
        a[0:2, 2:4] = np.eye(2)
        a[2:4, 0:2] = -minv @ stiffness
        a[2:4, 2:4] = -minv @ damping
        b = np.zeros((4, 1))
        b[2:4, :] = minv @ self.input_matrix()
        return a, b

    def on_blocks_step_velocity(self, t_s: FloatArray, volts: float, t0_s: float = 0.0) -> FloatArray:
        """(5.28): ẋ(t) = (A4/A3)(1 − exp(−(A3/A2)(t − t0)))·V for t ≥ t0 (frictionless)."""
        p = self.params
        tau = np.clip(np.asarray(t_s, dtype=float) - t0_s, 0.0, None)
        return (p.a4_n_per_v / p.a3_ns_per_m) * (1.0 - np.exp(-(p.a3_ns_per_m / p.a2_kg) * tau)) * volts
