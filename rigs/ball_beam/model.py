"""Ball and beam (thesis (3.3)): q = (θ beam angle, r ball position along the beam), torque τ on θ.

    M = [[Ī + 7/5 m R_o² + m r², −7/5 m R_o], [−7/5 m R_o, 7/5 m]]
    C = [[m r ṙ, m r θ̇], [−m r θ̇, 0]],   C_D = diag(0, C_d),
    G = [r m g cos θ − R_o m g sin θ, m g sin θ]                                    (3.3)

M is the kinetic energy of the beam (Ī) and of a solid sphere (radius R_o, centre R_o above the beam
axis) rolling without slip; C is its Christoffel factorisation; the printed C[2,2] = C_d is the
rolling damping and lives in C_D here. G is the gradient of m g (r sin θ + R_o cos θ). r is measured
from the beam's centre (the pivot), positive where θ > 0 lifts the beam.

The trajectory specifies the *unactuated* axis r; the law generates the beam angle's desired history
from the lower (r) row of (2.2), solved for θ̈_d (M[r, θ] = −7/5 m R_o ≠ 0).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from controllers.trajectory import SingleAxis
from labd.core.section import Section
from rigs.ball_beam.config import BallBeamPlant, BallBeamSensors
from rigs.ball_beam.trajectory import BallCosineTrajectory, validate_ball_trajectory
from rigs.base import (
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
from rigs.sensors import SensorScale


class BallBeamRig(RigModel):
    """The ball and beam of Chapter 3 as a rig: one torque input, the ball's position specified."""

    name = "ball-beam"
    title = "ball and beam: torque on the beam, the ball's position tracked"
    source = "thesis Chapter 3, (3.3)–(3.5), Tables 3.3–3.4"
    axes = (
        Axis("theta", AxisKind.ANGULAR, True, "beam angle from level"),
        Axis("r", AxisKind.LINEAR, False, "ball position from the pivot"),
    )
    inputs = (Input("torque_nm", "N·m", "theta", "beam motor torque"),)
    sensors = (
        Sensor("beam", "theta", "encoder", "beam angle encoder"),
        Sensor("ball", "r", "analog", "ball position sensor"),
    )
    specified = ("r",)
    desired_mode = "acceleration"
    trajectories = ("ball-cosine",)
    plant_model: ClassVar[type[Section]] = BallBeamPlant
    sensors_model: ClassVar[type[Section]] = BallBeamSensors

    def __init__(self, plant: BallBeamPlant | None = None) -> None:
        p = plant if plant is not None else BallBeamPlant()
        super().__init__(p)
        self.p = p
        m, ro = p.ball_mass_kg, p.ball_radius_m
        self._m75 = 1.4 * m  # 7/5 m
        self._m75ro = 1.4 * m * ro  # 7/5 m R_o
        self._i0 = p.beam_inertia_kgm2 + 1.4 * m * ro * ro  # Ī + 7/5 m R_o²
        self._damping = np.diag([0.0, p.rolling_damping_ns_per_m])

    # --- (3.3) -------------------------------------------------------------------------------------
    def mass_matrix(self, q: FloatArray) -> FloatArray:
        m, r = self.p.ball_mass_kg, q[1]
        return np.array([[self._i0 + m * r * r, -self._m75ro], [-self._m75ro, self._m75]])

    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        mr = self.p.ball_mass_kg * q[1]
        return np.array([[mr * dq[1], mr * dq[0]], [-mr * dq[0], 0.0]])

    def damping_matrix(self) -> FloatArray:
        return self._damping

    def gravity_vector(self, q: FloatArray) -> FloatArray:
        p = self.p
        mg = p.ball_mass_kg * p.gravity_mps2
        c, s = math.cos(q[0]), math.sin(q[0])
        return np.array([q[1] * mg * c - p.ball_radius_m * mg * s, mg * s])

    def accelerations(self, q: FloatArray, dq: FloatArray, force: FloatArray) -> FloatArray:
        """q̈ of (3.3) in closed form (the 2 × 2 solve written out: the simulator calls this often)."""
        p = self.p
        m, r = p.ball_mass_kg, q[1]
        dth, dr = dq[0], dq[1]
        mg = m * p.gravity_mps2
        c, s = math.cos(q[0]), math.sin(q[0])
        rhs0 = force[0] - 2.0 * m * r * dr * dth - (r * mg * c - p.ball_radius_m * mg * s)
        rhs1 = force[1] + m * r * dth * dth - p.rolling_damping_ns_per_m * dr - mg * s
        m11, m12, m22 = self._i0 + m * r * r, -self._m75ro, self._m75
        det = m11 * m22 - m12 * m12
        return np.array([(m22 * rhs0 - m12 * rhs1) / det, (m11 * rhs1 - m12 * rhs0) / det])

    @property
    def input_gain(self) -> float:
        return 1.0  # the input is the torque itself

    def model_kernels(self) -> Any:
        """(3.3) and (3.5) compiled (rigs.ball_beam.kernels), for the compiled law, observer and plant."""
        from controllers.model_kernels import ModelKernels, no_auxiliary_rates  # numba: loaded when asked
        from rigs.ball_beam import kernels as k

        p = self.p
        params = np.array(
            [self._i0, p.ball_mass_kg, self._m75ro, self._m75, p.rolling_damping_ns_per_m, p.gravity_mps2,
             p.ball_radius_m]
        )  # fmt: skip
        return ModelKernels(
            params, self._damping.copy(), k.mass, k.coriolis, k.gravity, k.accelerations, no_auxiliary_rates,
            k.u2,
        )  # fmt: skip

    def energy_j(self, q: FloatArray, dq: FloatArray) -> float:
        p = self.p
        kinetic = 0.5 * float(dq @ self.mass_matrix(q) @ dq)
        height = q[1] * math.sin(q[0]) + p.ball_radius_m * math.cos(q[0])  # of the ball's centre
        return kinetic + p.ball_mass_kg * p.gravity_mps2 * height

    # --- the law's part ----------------------------------------------------------------------------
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
        """(3.5): −m g sin θ + m r θ̇ θ̇_d + C_d(−ṙ_d + λ₂(r − r_d)) − 7/5 m (r̈_d − λ₂(ṙ − ṙ_d)).

        Feedback linearisation of the r row of (2.2): it cancels G_r, C_D q̇_r, M[r,r] q̈_r and the θ̇_d
        part of C[r,θ] q̇_r (the printed "r̈" is r̈_d). Table 3.3 has γ = 0, and (3.5) no γ term.
        """
        p = self.p
        m, l2 = p.ball_mass_kg, lam[1]
        e_r, de_r = q[1] - q_d[1], dq[1] - dq_d[1]
        val = (
            -m * p.gravity_mps2 * math.sin(q[0])
            + m * q[1] * dq[0] * dq_d[0]
            + p.rolling_damping_ns_per_m * (-dq_d[1] + l2 * e_r)
            - self._m75 * (ddq_d[1] - l2 * de_r)
        )
        return np.array([val])

    # --- description -------------------------------------------------------------------------------
    def sensor_scales(self, sensors: Section) -> list[SensorScale]:
        """The beam's encoder, and the ball's 12-bit analog channel (codes clip at the beam's ends)."""
        assert isinstance(sensors, BallBeamSensors)
        return [
            SensorScale(sensors.beam_counts_per_rev / (2.0 * math.pi), sensors.beam_zero_counts),
            SensorScale(sensors.ball_counts_per_m, sensors.ball_zero_counts, full_scale_counts=4095),
        ]

    def trajectory(
        self, cfg: Any, limits: Section, max_input: float, base_dir: Any = None, duration_s: float = 60.0
    ) -> Any:
        """(3.4) from ``[trajectory]``: r_d = amplitude_m (1 − cos ω t) + offset_m; refused off the beam."""

        traj = BallCosineTrajectory(cfg.amplitude_m, cfg.omega_radps, cfg.offset_m)
        validate_ball_trajectory(traj, self.p)
        return SingleAxis(traj)

    def limits(self, limits: Any = None, max_input: float | None = None) -> RigLimits:
        p = self.p
        return RigLimits(
            axes={
                "theta": AxisLimit(position=p.max_beam_angle_rad),
                "r": AxisLimit(position=p.beam_half_length_m),
            },
            inputs={"torque_nm": p.max_torque_nm},
        )

    def parameters(self) -> list[Parameter]:
        p = self.p
        src = p.source
        return [
            Parameter("Ī", p.beam_inertia_kgm2, "kg·m²", src),
            Parameter("m", p.ball_mass_kg, "kg", src),
            Parameter("R_o", p.ball_radius_m, "m", src),
            Parameter("C_d", p.rolling_damping_ns_per_m, "N·s/m", src),
            Parameter("g", p.gravity_mps2, "m/s²", src),
            Parameter("beam half length", p.beam_half_length_m, "m", src),
            Parameter("max beam angle", p.max_beam_angle_rad, "rad", src),
            Parameter("max torque", p.max_torque_nm, "N·m", src),
        ]
