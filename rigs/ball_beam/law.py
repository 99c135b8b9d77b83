"""The DLA law with the thesis's ball-and-beam constants (Table 3.3, θ of Table 3.4)."""

from __future__ import annotations

from typing import Literal

from controllers.dla import DlaLaw
from rigs.ball_beam.config import BallBeamPlant
from rigs.ball_beam.model import BallBeamRig

#: K_Df of Table 3.3 in the axis order (θ, r); eigenvalues 3.96186 and 607.038 (Table 3.4's c1, c2)
KDF_TABLE_3_3 = ((5.0, -25.0), (-25.0, 606.0))
LAMBDA_TABLE_3_3 = (0.05, 2.0)


def thesis_law(
    plant: BallBeamPlant | None = None,
    integrator: Literal["euler", "rk4"] = "euler",
    initial_beam_angle_rad: float = 0.0,
) -> DlaLaw:
    """Table 3.3: Λ = diag(0.05, 2), γ = 0 (printed "ν 0.0"), α = 1, β = −1000; θ = 0.9910 (Table 3.4).

    ``plant`` is the controller's model (default Table 3.3); θ_d starts at ``initial_beam_angle_rad``
    with θ̇_d = 0.
    """
    return DlaLaw(
        BallBeamRig(plant),
        kdf=KDF_TABLE_3_3,
        lam=LAMBDA_TABLE_3_3,
        gamma=0.0,
        alpha1=1.0,
        beta=-1000.0,
        integrator=integrator,
        bound_theta=0.9910,
        initial_q_d=[initial_beam_angle_rad],
        initial_dq_d=[0.0],
    )
