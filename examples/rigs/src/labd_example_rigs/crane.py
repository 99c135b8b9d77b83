"""A gantry crane: a trolley on a rail (x, driven) carrying a load on a cable (θ, swinging, not driven).

    M = [[M_t + m, m l cos θ], [m l cos θ, m l²]],   C = [[0, −m l sin θ · θ̇], [0, 0]],
    C_D = diag(b_t, 0),   G = [0, m g l sin θ],   B = [1, 0]ᵀ (the drive force, N)      (2.1)

θ is measured from hanging straight down, so θ = 0 is stable and the laws' job is to move the trolley
without letting the load swing. The description is all a rig is: axes, input, sensors, the matrices of
(2.1), limits and config blocks; labd builds the observer, the laws and the simulator from them.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from controllers.trajectory import SingleAxis, trajectory_from_config, validate_trajectory
from labd.core.section import Section, q
from rigs.base import Axis, AxisKind, AxisLimit, FloatArray, Input, Parameter, RigLimits, RigModel, Sensor
from rigs.sensors import SensorScale


class CranePlant(Section):
    """``[rig.plant]`` (and ``[sim.plant]``): the crane's constants."""

    trolley_mass_kg: float = q(1.0, "kg", gt=0, le=1e4)
    load_mass_kg: float = q(0.5, "kg", gt=0, le=1e4)
    cable_length_m: float = q(0.5, "m", gt=0, le=100)
    trolley_damping_ns_per_m: float = q(2.0, "N·s/m, viscous friction of the trolley", ge=0, le=1e6)
    gravity_mps2: float = q(9.81, "m/s²", gt=0, le=100)
    travel_m: float = q(0.8, "m, |x| the rail allows", gt=0, le=100)
    max_velocity_mps: float = q(1.0, "m/s a trajectory may ask for", gt=0, le=100)
    max_acceleration_mps2: float = q(3.0, "m/s² a trajectory may ask for", gt=0, le=1000)
    max_swing_rad: float = q(0.6, "rad, |θ| the load may swing", gt=0, le=1.5)


class CraneSensors(Section):
    """``[rig.sensors]``: a trolley encoder and a cable-angle encoder."""

    trolley_counts_per_m: float = q(20000.0, "counts/m", gt=0)
    swing_counts_per_rev: int = q(4096, "counts/rev", gt=0)


class GantryCraneRig(RigModel):
    """A gantry crane: trolley position x driven by a force, the load's swing angle θ free."""

    name = "gantry-crane"
    title = "gantry crane: a force on the trolley, the load swinging below it"
    source = "examples/rigs (a plugin rig)"
    axes = (
        Axis("x", AxisKind.LINEAR, True, "trolley position"),
        Axis("theta", AxisKind.ANGULAR, False, "load swing from hanging down"),
    )
    inputs = (Input("force_n", "N", "x", "trolley drive force"),)
    sensors = (
        Sensor("trolley", "x", "encoder", "trolley encoder (counts/m)"),
        Sensor("swing", "theta", "encoder", "swing encoder (counts/rev)"),
    )
    specified = ("x",)
    trajectories = ("smooth_step", "min_jerk", "cosine")
    controllers = ("lqr", "linear")  # no u₂ stabiliser is written for the DLA here
    plant_model: ClassVar[type[Section]] = CranePlant
    sensors_model: ClassVar[type[Section]] = CraneSensors

    def __init__(self, plant: CranePlant | None = None) -> None:
        p = plant if plant is not None else CranePlant()
        super().__init__(p)
        self.p = p

    # --- (2.1) ---------------------------------------------------------------------------------------
    def mass_matrix(self, q: FloatArray) -> FloatArray:
        p = self.p
        ml = p.load_mass_kg * p.cable_length_m
        c = ml * math.cos(q[1])
        return np.array([[p.trolley_mass_kg + p.load_mass_kg, c], [c, ml * p.cable_length_m]])

    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        ml = self.p.load_mass_kg * self.p.cable_length_m
        return np.array([[0.0, -ml * math.sin(q[1]) * dq[1]], [0.0, 0.0]])

    def damping_matrix(self) -> FloatArray:
        return np.diag([self.p.trolley_damping_ns_per_m, 0.0])

    def gravity_vector(self, q: FloatArray) -> FloatArray:
        p = self.p
        return np.array([0.0, p.load_mass_kg * p.gravity_mps2 * p.cable_length_m * math.sin(q[1])])

    @property
    def input_gain(self) -> float:
        return 1.0  # the input is the force itself

    def energy_j(self, q: FloatArray, dq: FloatArray) -> float:
        p = self.p
        kinetic = 0.5 * float(dq @ self.mass_matrix(q) @ dq)
        return kinetic - p.load_mass_kg * p.gravity_mps2 * p.cable_length_m * math.cos(q[1])

    # --- sensors, limits, trajectories ----------------------------------------------------------------
    def sensor_scales(self, sensors: Section) -> list[SensorScale]:
        assert isinstance(sensors, CraneSensors)
        return [
            SensorScale(sensors.trolley_counts_per_m),
            SensorScale(sensors.swing_counts_per_rev / (2.0 * math.pi)),
        ]

    def limits(self, limits: Any = None, max_input: float | None = None) -> RigLimits:
        p = self.p
        return RigLimits(
            axes={"x": AxisLimit(position=p.travel_m), "theta": AxisLimit(position=p.max_swing_rad)},
            inputs={"force_n": max_input if max_input is not None else math.inf},
        )

    def trajectory(
        self, cfg: Any, limits: Section, max_input: float, base_dir: Any = None, duration_s: float = 60.0
    ) -> Any:
        """The trolley's path (``[trajectory]``), refused beyond the rail or the plant's motion limits."""
        traj = trajectory_from_config(cfg, base_dir)
        validate_trajectory(traj, self.p)
        return SingleAxis(traj)

    def parameters(self) -> list[Parameter]:
        p = self.p
        return [
            Parameter("M_t", p.trolley_mass_kg, "kg"),
            Parameter("m", p.load_mass_kg, "kg"),
            Parameter("l", p.cable_length_m, "m"),
            Parameter("b_t", p.trolley_damping_ns_per_m, "N·s/m"),
            Parameter("g", p.gravity_mps2, "m/s²"),
        ]
