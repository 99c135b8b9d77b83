"""Controller, observer, anti-stiction and trajectory blocks (owned by ``controllers/``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from labd.config._base import Section, q


class DlaParams(Section):
    """Direct Lyapunov Approach tracking law constants (Table 5.2 / appendix)."""

    source: str = q("thesis Table 5.2 and appendix", "text")
    kdf: list[list[float]] = q([[40.0, -50.0], [-50.0, 75.0]], "K_Df, symmetric positive definite")
    gamma: float = q(0.5, "1/s: K̄_D = γM (2.25); the appendix calls it alpha", gt=0)
    alpha1: float = q(1.0, "α₁ of (2.23)", ge=0)
    lambda_: list[float] = Field(
        [0.85, 1.7],
        alias="lambda",
        description="1/s: diagonal of Λ (2.3)",
        json_schema_extra={"unit": "1/s"},
    )
    beta: float = q(-100.0, "1/s: β of (2.19), negative", lt=0)
    coriolis: Literal["physical", "appendix"] = q(
        "physical", "'physical' (5.26) or 'appendix' (extra C[1,1] = m_p l² θ̇/3, DESIGN §3)"
    )
    integrator: Literal["euler", "rk4"] = q("euler", "controller-state integrator")

    model_config = Section.model_config | {"populate_by_name": True}


class LinearParams(Section):
    """The appendix's linear state feedback, volts per unit of state."""

    gains: list[float] = q(
        [10.5502, 15.7776, -100.3822, -31.3320], "V per (m, m/s, rad, rad/s) of (x, ẋ, θ, θ̇)"
    )


class LqrParams(Section):
    """LQR designed on the model linearised about upright; state order (x, θ, ẋ, θ̇)."""

    q_diag: list[float] = q([2500.0, 100.0, 0.0, 0.0], "weights on (x, θ, ẋ, θ̇)")
    r: float = q(1.0, "weight on volts²", gt=0)


class ControllerConfig(Section):
    """Which law runs, and the constants of each."""

    kind: Literal["dla", "linear", "lqr"] = q("dla", "control law")
    dla: DlaParams = DlaParams()
    linear: LinearParams = LinearParams()
    lqr: LqrParams = LqrParams()


class ObserverConfig(Section):
    """Luenberger observer on the model linearised about upright."""

    poles: list[float] = q([-10.0, -11.0, -12.0, -13.0], "1/s, continuous-time, all < 0")


class AntistictionConfig(Section):
    """Friction feed-forward keyed on the observer's velocity estimate (DESIGN §4)."""

    source: str = q("assumed (DESIGN §4) until a friction test runs", "text")
    enabled: bool = q(True, "bool")
    coulomb_pos_n: float = q(2.5, "newtons", ge=0)
    coulomb_neg_n: float = q(3.0, "newtons", ge=0)
    static_pos_n: float = q(4.0, "newtons", ge=0)
    static_neg_n: float = q(4.5, "newtons", ge=0)
    stribeck_velocity_mps: float = q(0.01, "m/s", gt=0)
    deadband_mps: float = q(0.003, "m/s", ge=0)


class TrajectoryConfig(Section):
    """The desired cart trajectory."""

    kind: Literal["cosine", "smooth_step", "min_jerk", "csv"] = q("cosine", "trajectory shape")
    amplitude_m: float = q(0.2, "m: a of x_d = a(1 - cos ωt)")
    omega_radps: float = q(0.25, "rad/s: ω of x_d = a(1 - cos ωt)", gt=0)
    start_m: float = q(0.0, "m (smooth_step, min_jerk)")
    target_m: float = q(0.1, "m (smooth_step, min_jerk)")
    move_s: float = q(2.0, "s (smooth_step, min_jerk)", gt=0)
    delay_s: float = q(0.0, "s before a move starts", ge=0)
    csv_path: str | None = q(None, "path of a CSV with columns t_s,x_m (csv)")
