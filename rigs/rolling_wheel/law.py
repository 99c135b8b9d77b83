"""The DLA law with the thesis's rolling-wheel constants (Table 4.1), for either θ_d scheme."""

from __future__ import annotations

from typing import Literal

from controllers.dla import DlaLaw
from rigs.rolling_wheel.model import RollingWheelPlant, RollingWheelRig
from rigs.rolling_wheel.path import FigureEightPath

KDF_TABLE_4_1 = ((20.0, -1.0, -3.0), (-1.0, 20.0, 1.0), (-3.0, 1.0, 2.0))
LAMBDA_TABLE_4_1 = (1.0, 1.0, 10.0)


def thesis_law(
    path: FigureEightPath,
    plant: RollingWheelPlant | None = None,
    integrator: Literal["euler", "rk4"] = "euler",
) -> DlaLaw:
    """Table 4.1: Λ = diag(1, 1, 10), γ = 0.75 (printed "ν"), α = 1, β = −100, K_Df as printed.

    The scheme follows ``plant.theta_desired``. Scheme 2 starts θ_d at the path's θ_d(0) and takes the
    path's θ̇_d(0) as the "previous" θ̇_d of the first backward difference, so a run that starts on
    the path starts with q̈_d,θ ≈ 0. The K_D guard is the eigenvalue band: K_D moves far from K_Df
    here (kd33 2 → 12.3) while staying positive definite.
    """
    rig = RollingWheelRig(plant)
    q_d0, dq_d0, _ = path.sample(0.0)
    velocity = rig.desired_mode == "velocity"
    return DlaLaw(
        rig,
        kdf=KDF_TABLE_4_1,
        lam=LAMBDA_TABLE_4_1,
        gamma=0.75,
        alpha1=1.0,
        beta=-100.0,
        integrator=integrator,
        kd_guard="band",
        initial_q_d=[float(q_d0[1])] if velocity else None,
        initial_dq_d=[float(dq_d0[1])] if velocity else None,
    )
