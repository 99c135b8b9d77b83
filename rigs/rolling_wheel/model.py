"""The rolling wheel of thesis Chapter 4 (4.1): a uniform disc rolling without slip on a plane.

q = (ψ rolling angle, θ tilt from upright, φ heading); torques τ₁ on ψ and τ₂ on θ, φ unactuated:

    M = mR²·[[3/2, 0, 3/2 sin θ], [0, 5/4, 0], [3/2 sin θ, 0, (6 − 5 cos²θ)/4]]
    C = mR²·[[0, 5/2 cos θ φ̇, 0],
             [0, 0, −3/2 cos θ ψ̇ − 5/4 sin θ cos θ φ̇],
             [0, ½ cos θ (ψ̇ + 5 sin θ φ̇), 0]]
    G = [0, −m g R sin θ, 0]                                                          (4.1)

reconstructed from the damaged print of (4.1) and checked against the Lagrange–d'Alembert equations
of a disc (I = ½mR² about its axle, ¼mR² about a diameter) with the no-slip constraints (4.2)–(4.3)
ẋ = R cos φ ψ̇, ẏ = R sin φ ψ̇ (tests/test_rig_rolling_wheel.py). C q̇ conserves energy, but
Ṁ − 2C is not skew-symmetric. The contact point (x, y) is an auxiliary state (:mod:`.contact`).

Two ways to get θ's desired history (Chapter 4), chosen by ``theta_desired`` in ``[rig.plant]``:

- ``"inverse-dynamics"`` (scheme 1, :class:`RollingWheelRig`): every axis specified, θ_d from the φ
  row of (4.1) along the path (:class:`rigs.rolling_wheel.path.FigureEightPath`); u₂ makes the φ row
  of (2.2) vanish; desired_mode "none";
- ``"law"`` (scheme 2, :class:`RollingWheelThetaLawRig`): ψ and φ specified, θ̇_d from the φ row of
  (2.2) (M[φ, θ] = 0, so θ̈_d does not appear there), q̈_d by backward difference, u₂ = 0;
  desired_mode "velocity".

``RollingWheelRig(plant)`` returns the scheme-2 class when ``plant.theta_desired == "law"``, so a
registry that builds rigs by name gets the right one from the config.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, ClassVar, Literal

import numpy as np

from controllers.base import ControlLayout, Controller
from controllers.laws import LAWS, LawBuilder
from labd.core.errors import TrajectoryError
from labd.core.section import Section, q
from rigs.base import (
    AuxiliaryState,
    Axis,
    AxisKind,
    AxisLimit,
    FloatArray,
    Input,
    Parameter,
    RigLimits,
    RigModel,
    Sensor,
)
from rigs.rolling_wheel.feedforward import FeedForwardController, WheelFeedForward
from rigs.rolling_wheel.navigator import GUIDANCE_FIELDS, ContactPointGuidance, NavigatorParams
from rigs.rolling_wheel.path import figure_eight
from rigs.sensors import SensorScale


class RollingWheelPlant(Section):
    """Constants of (4.1) (Table 4.1), the θ_d scheme, and the rig's limits."""

    source: str = q("thesis Table 4.1 (limits: labd's assumption)", "text: where these numbers come from")
    wheel_mass_kg: float = q(5.0, "kg", gt=0)  # m
    wheel_radius_m: float = q(0.5, "m", gt=0)  # R
    gravity_mps2: float = q(9.81, "m/s^2", gt=0)  # g
    theta_desired: Literal["inverse-dynamics", "law"] = q(
        "inverse-dynamics",
        "text: θ_d from the φ row of (4.1) along the path (scheme 1) or from the φ row of (2.2) (scheme 2)",
    )
    max_tilt_rad: float = q(0.5, "rad either side of upright", gt=0)
    max_rolling_rate_radps: float = q(40.0, "rad/s", gt=0)
    max_torque_nm: float = q(20.0, "N*m on each actuated axis", gt=0)
    navigator: NavigatorParams = NavigatorParams()  # beyond the thesis: φ_d re-planned from x̂, ŷ


class RollingWheelSensors(Section):
    """Quadrature encoders on ψ, θ and φ (raw counts → q)."""

    counts_per_rev: int = q(4096, "counts/rev (all three encoders)", gt=0)
    psi_zero_counts: int = q(0, "counts at ψ = 0")
    theta_zero_counts: int = q(0, "counts with the wheel upright")
    phi_zero_counts: int = q(0, "counts at heading φ = 0 (along +X)")

    def positions(self, psi_counts: int, theta_counts: int, phi_counts: int) -> FloatArray:
        """q = (ψ, θ, φ) rad from the raw counts."""
        k = 2.0 * math.pi / self.counts_per_rev
        return np.array(
            [
                k * (psi_counts - self.psi_zero_counts),
                k * (theta_counts - self.theta_zero_counts),
                k * (phi_counts - self.phi_zero_counts),
            ]
        )


def _guided(build: LawBuilder) -> LawBuilder:
    """Every law runs inside :class:`~rigs.rolling_wheel.navigator.ContactPointGuidance` (the contact point
    and its desired value in the record; the navigator when ``[rig.plant.navigator]`` enables it)."""

    def guided(rig: RollingWheelRig, controller: Any, period_s: float, trajectory: Any = None) -> Controller:
        law = build(rig, controller, period_s, trajectory)
        if trajectory is None:
            return law
        layout = ControlLayout(rig.n, rig.m, len(rig.extra_fields), record=law.record)
        phi = rig.axis_index("phi")
        nav = rig.p.navigator
        return ContactPointGuidance(law, trajectory.path, trajectory, layout, rig.specified, nav, phi)

    return guided


def _feedforward(
    rig: RollingWheelRig, controller: Any, period_s: float, trajectory: Any = None
) -> Controller:
    """The inverse-dynamics torques of (4.1) along the path, no feedback."""
    return FeedForwardController(rig, trajectory.path)


class RollingWheelRig(RigModel):
    """The rolling wheel, scheme 1: ψ, θ, φ all specified by the figure-eight path and (4.1)."""

    name = "rolling-wheel"
    title = "rolling wheel: torques on rolling and tilt, heading unactuated, a figure eight in X-Y"
    source = "thesis Chapter 4, (4.1)–(4.7), Table 4.1"
    axes = (
        Axis("psi", AxisKind.ANGULAR, True, "wheel rolling angle"),
        Axis("theta", AxisKind.ANGULAR, True, "wheel tilt from upright"),
        Axis("phi", AxisKind.ANGULAR, False, "wheel heading from +X"),
    )
    inputs = (
        Input("tau_psi_nm", "N·m", "psi", "rolling torque τ₁"),
        Input("tau_theta_nm", "N·m", "theta", "tilt torque τ₂"),
    )
    sensors = (
        Sensor("psi", "psi", "encoder", "rolling angle encoder"),
        Sensor("theta", "theta", "encoder", "tilt encoder"),
        Sensor("phi", "phi", "encoder", "heading encoder"),
    )
    specified: ClassVar[tuple[str, ...]] = ("psi", "theta", "phi")
    desired_mode: ClassVar[Literal["acceleration", "velocity", "none"]] = "none"
    trajectories = ("figure-eight",)
    plant_model: ClassVar[type[Section]] = RollingWheelPlant
    sensors_model: ClassVar[type[Section]] = RollingWheelSensors
    controllers = ("dla", "feedforward", "linear", "lqr")
    laws: ClassVar[Mapping[str, LawBuilder]] = {
        name: _guided(build)
        for name, build in {
            **{k: law.build for k, law in LAWS.items() if law.build},
            "feedforward": _feedforward,
        }.items()
    }
    auxiliary = (
        AuxiliaryState("contact_x_m", "m", "contact point x (4.2)"),
        AuxiliaryState("contact_y_m", "m", "contact point y (4.3)"),
    )
    extra_fields = GUIDANCE_FIELDS

    def __new__(cls, plant: RollingWheelPlant | None = None) -> Any:
        # the config's theta_desired picks the scheme (see the module docstring)
        if cls is RollingWheelRig and plant is not None and plant.theta_desired == "law":
            return super().__new__(RollingWheelThetaLawRig)
        return super().__new__(cls)

    def __init__(self, plant: RollingWheelPlant | None = None) -> None:
        p = plant if plant is not None else RollingWheelPlant()
        super().__init__(p)
        self.p = p
        self._mr2 = p.wheel_mass_kg * p.wheel_radius_m**2
        self._mgr = p.wheel_mass_kg * p.gravity_mps2 * p.wheel_radius_m
        self._damping = np.zeros((3, 3))

    # --- (4.1) -------------------------------------------------------------------------------------
    def mass_matrix(self, q: FloatArray) -> FloatArray:
        k = self._mr2
        s, c = math.sin(q[1]), math.cos(q[1])
        return np.array(
            [
                [1.5 * k, 0.0, 1.5 * k * s],
                [0.0, 1.25 * k, 0.0],
                [1.5 * k * s, 0.0, k * (6.0 - 5.0 * c * c) / 4.0],
            ]
        )

    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        k = self._mr2
        s, c = math.sin(q[1]), math.cos(q[1])
        dpsi, dphi = dq[0], dq[2]
        return np.array(
            [
                [0.0, 2.5 * k * c * dphi, 0.0],
                [0.0, 0.0, k * (-1.5 * c * dpsi - 1.25 * s * c * dphi)],
                [0.0, 0.5 * k * c * (dpsi + 5.0 * s * dphi), 0.0],
            ]
        )

    def damping_matrix(self) -> FloatArray:
        return self._damping  # the thesis's wheel has no damping

    def gravity_vector(self, q: FloatArray) -> FloatArray:
        return np.array([0.0, -self._mgr * math.sin(q[1]), 0.0])

    def accelerations(self, q: FloatArray, dq: FloatArray, force: FloatArray) -> FloatArray:
        """q̈ of (4.1) in closed form: θ decouples in M, (ψ, φ) is a 2 × 2 solve."""
        k = self._mr2
        s, c = math.sin(q[1]), math.cos(q[1])
        dpsi, dth, dphi = dq[0], dq[1], dq[2]
        r0 = force[0] - 2.5 * k * c * dphi * dth
        r1 = force[1] - k * (-1.5 * c * dpsi - 1.25 * s * c * dphi) * dphi + self._mgr * s
        r2 = force[2] - 0.5 * k * c * (dpsi + 5.0 * s * dphi) * dth
        a, b, e = 1.5 * k, 1.5 * k * s, k * (6.0 - 5.0 * c * c) / 4.0
        det = a * e - b * b
        return np.array([(e * r0 - b * r2) / det, r1 / (1.25 * k), (a * r2 - b * r0) / det])

    @property
    def input_gain(self) -> float:
        return 1.0  # the inputs are the torques themselves

    def model_kernels(self) -> Any:
        """(4.1)–(4.3) and this scheme's u₂ compiled (rigs.rolling_wheel.kernels)."""
        from controllers.model_kernels import ModelKernels  # numba: loaded when asked
        from rigs.rolling_wheel import kernels as k

        params = np.array([self._mr2, self._mgr, self.p.wheel_radius_m])
        return ModelKernels(
            params, self._damping.copy(), k.mass, k.coriolis, k.gravity, k.accelerations, k.auxiliary_rates,
            k.u2_inverse_dynamics,
        )  # fmt: skip

    def energy_j(self, q: FloatArray, dq: FloatArray) -> float:
        return 0.5 * float(dq @ self.mass_matrix(q) @ dq) + self._mgr * math.cos(q[1])

    def auxiliary_rates(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        """The contact point's (ẋ, ẏ) (4.2)–(4.3)."""
        speed = self.p.wheel_radius_m * dq[0]
        return np.array([speed * math.cos(q[2]), speed * math.sin(q[2])])

    # --- the law's part ----------------------------------------------------------------------------
    def lower_row(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        lam: FloatArray,
        gamma: float,
    ) -> float:
        """The φ row of (2.2) without u₂: [M q̈_r + (C + C_D) q̇_r − γ M s + G]_φ (generalised force)."""
        e = q - q_d
        de = dq - dq_d
        dq_r = dq_d - lam * e
        ddq_r = ddq_d - lam * de
        s = dq - dq_r
        mrow = self.mass_matrix(q)[2]
        crow = (self.coriolis_matrix(q, dq) + self._damping)[2]
        return float(mrow @ ddq_r + crow @ dq_r - gamma * (mrow @ s) + self.gravity_vector(q)[2])

    def u2(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        lam: FloatArray,
        gamma: float,
    ) -> FloatArray:
        """Scheme 1: every axis specified, so u₂ makes the φ row of (2.2) vanish (Chapter 4)."""
        return np.array([-self.lower_row(q, dq, q_d, dq_d, ddq_d, lam, gamma)])

    # --- description -------------------------------------------------------------------------------
    def sensor_scales(self, sensors: Section) -> list[SensorScale]:
        assert isinstance(sensors, RollingWheelSensors)
        k = sensors.counts_per_rev / (2.0 * math.pi)
        return [
            SensorScale(k, sensors.psi_zero_counts),
            SensorScale(k, sensors.theta_zero_counts),
            SensorScale(k, sensors.phi_zero_counts),
        ]

    def trajectory(
        self, cfg: Any, limits: Section, max_input: float, base_dir: Any = None, duration_s: float = 60.0
    ) -> Any:
        """The figure eight (4.6)–(4.7) of ``[trajectory]`` (radius_m, omega_radps) over the run's length,
        refused where it tilts or spins the wheel beyond its limits."""

        path = figure_eight(cfg.radius_m, cfg.omega_radps, self.p.wheel_radius_m, duration_s + 0.5)
        pk = path.peaks()
        p = self.p
        if pk.position_m > p.max_tilt_rad:
            raise TrajectoryError(
                f"trajectory {path.description} tilts the wheel to |θ_d| = {pk.position_m:.4g} rad, beyond "
                f"max_tilt_rad {p.max_tilt_rad:g} rad (it falls over)"
            )
        if pk.velocity_mps > p.max_rolling_rate_radps:
            raise TrajectoryError(
                f"trajectory {path.description} needs |ψ̇_d| = {pk.velocity_mps:.4g} rad/s, above "
                f"max_rolling_rate_radps {p.max_rolling_rate_radps:g} rad/s"
            )
        # the torques (4.1) asks for along the path (inverse dynamics, as the feed-forward applies them)
        ff = WheelFeedForward(RollingWheelRig(p), path)
        limit = min(p.max_torque_nm, max_input)
        for t in np.linspace(0.0, path.duration_s, 1001):
            tau = ff.torques(float(t))
            worst = float(np.max(np.abs(tau)))
            if worst > limit:
                which = "max_torque_nm" if limit == p.max_torque_nm else "safety.max_volts"
                raise TrajectoryError(
                    f"trajectory {path.description} needs |τ| = {worst:.4g} N·m at t = {t:.3g} s, above "
                    f"{which} {limit:g} N·m"
                )
        return WheelPath(path, self.specified_indices)

    def initial_desired(self, trajectory: Any) -> tuple[list[float] | None, list[float] | None]:
        """Scheme 2 starts θ_d on the path (θ_d(0), θ̇_d(0)); scheme 1 has no unspecified axis."""
        if self.desired_mode != "velocity" or trajectory is None:
            return None, None
        q_d0, dq_d0, _ = trajectory.path.sample(0.0)
        return [float(q_d0[1])], [float(dq_d0[1])]

    def limits(self, limits: Any = None, max_input: float | None = None) -> RigLimits:
        p = self.p
        return RigLimits(
            axes={
                "psi": AxisLimit(velocity=p.max_rolling_rate_radps),
                "theta": AxisLimit(position=p.max_tilt_rad),
                "phi": AxisLimit(),
            },
            inputs={"tau_psi_nm": p.max_torque_nm, "tau_theta_nm": p.max_torque_nm},
        )

    def parameters(self) -> list[Parameter]:
        p = self.p
        src = p.source
        return [
            Parameter("m", p.wheel_mass_kg, "kg", src),
            Parameter("R", p.wheel_radius_m, "m", src),
            Parameter("g", p.gravity_mps2, "m/s²", src),
            Parameter("θ_d scheme", p.theta_desired, "", src),
            Parameter("max tilt", p.max_tilt_rad, "rad", src),
            Parameter("max rolling rate", p.max_rolling_rate_radps, "rad/s", src),
            Parameter("max torque", p.max_torque_nm, "N·m", src),
            Parameter("navigator", p.navigator.enabled, "", "labd, beyond the thesis (docs/rigs.md)"),
        ]


class WheelPath:
    """The figure eight as the pipeline's desired history of the rig's specified axes."""

    def __init__(self, path: Any, specified: tuple[int, ...]) -> None:
        self.path = path
        self.specified = list(specified)
        self.description = path.description
        self.last_t_s = 0.0

    def sample(self, t_s: float) -> tuple[list[float], list[float], list[float]]:
        self.last_t_s = t_s  # the tick's time, for the contact point's desired value (navigator)
        q, dq, ddq = self.path.sample_values(t_s)
        s = self.specified
        return [q[i] for i in s], [dq[i] for i in s], [ddq[i] for i in s]


class RollingWheelThetaLawRig(RollingWheelRig):
    """The rolling wheel, scheme 2: ψ and φ specified, θ̇_d from the φ row of (2.2), u₂ = 0."""

    specified: ClassVar[tuple[str, ...]] = ("psi", "phi")
    desired_mode: ClassVar[Literal["acceleration", "velocity", "none"]] = "velocity"

    def u2(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        lam: FloatArray,
        gamma: float,
    ) -> FloatArray:
        """Scheme 2: θ_d comes from the φ row of (2.2) itself, so that row holds with u₂ = 0."""
        return np.zeros(1)

    def model_kernels(self) -> Any:
        """Scheme 1's kernels with this scheme's u₂ = 0."""
        from rigs.rolling_wheel import kernels as k

        return replace(super().model_kernels(), u2=k.u2_zero)
