"""The cart rigs: q = (x cart position, θ pendulum angle from upright), one input on the cart row.

The physics is :class:`rigs.cart.model.CartPendulumModel` ((5.26); the Chapter 3 cart is the same
model with A2 = A3 = 0 and A4 = 1). u₂ is (5.32). The two rigs differ only in their input: DAQ volts
through the amplifier (A4 N/V) or an ideal force (b = 1).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from controllers.base import Controller
from controllers.laws import LawBuilder, ObserverBuilder
from controllers.linear import LinearFeedback
from controllers.pipeline import Observer
from controllers.trajectory import SingleAxis, trajectory_from_config, validate_trajectory
from labd.core.section import Section
from rigs.base import (
    Axis,
    AxisKind,
    AxisLimit,
    AxisSafety,
    FloatArray,
    Input,
    Parameter,
    RigLimits,
    RigModel,
    Sensor,
)
from rigs.cart.config import (
    EncoderParams,
    IdealCartPlant,
    InitialState,
    LimitParams,
    PlantParams,
    SimEncoderParams,
)
from rigs.cart.dla import CartDla, CartStabiliser
from rigs.cart.linear import LqrFeedback
from rigs.cart.model import CartPendulumModel, CartPendulumParams
from rigs.cart.observer import LuenbergerObserver
from rigs.cart.sensors import EncoderScale
from rigs.sensors import SensorScale

_AXES = (
    Axis("x", AxisKind.LINEAR, True, "cart position"),
    Axis("theta", AxisKind.ANGULAR, False, "pendulum angle from upright"),
)
_SENSORS = (
    Sensor("cart", "x", "encoder", "cart encoder (counts/m)"),
    Sensor("pendulum", "theta", "encoder", "pendulum encoder (counts/rev)"),
)


# the cart's fast laws and observer (closed-form DLA, the appendix's linear feedback, its LQR, the unrolled
# Luenberger observer), tested equal to the generic ones of controllers.laws
def _cart_dla(rig: LabCartRig, controller: Any, period_s: float, trajectory: Any = None) -> Controller:
    return CartDla(rig.params, controller.dla, input_gain=rig.input_gain)


def _cart_linear(rig: LabCartRig, controller: Any, period_s: float, trajectory: Any = None) -> Controller:
    return LinearFeedback(controller.linear.gains)


def _cart_lqr(rig: LabCartRig, controller: Any, period_s: float, trajectory: Any = None) -> Controller:
    return LqrFeedback(rig.model, controller.lqr.q_diag, controller.lqr.r, period_s)


def _cart_luenberger(rig: LabCartRig, settings: Any, scales: Sequence[Any], period_s: float) -> Observer:
    return LuenbergerObserver(rig.model, settings.poles, period_s)


class LabCartRig(RigModel):
    """The laboratory cart of Chapter 5: DC motor, chain drive, encoders, amplifier; input in DAQ volts."""

    name = "lab-cart"
    title = "laboratory inverted pendulum cart (DC motor, chain, amplifier; DAQ volts)"
    source = "thesis Chapter 5, model (5.26), appendix constants, Table 5.2"
    axes = _AXES
    inputs: ClassVar[tuple[Input, ...]] = (Input("volts", "V", "x", "DAQ voltage to the amplifier"),)
    sensors = _SENSORS
    specified = ("x",)
    desired_mode = "acceleration"
    trajectories = ("cosine", "smooth_step", "min_jerk", "csv")
    plant_model: ClassVar[type[Section]] = PlantParams
    sensors_model: ClassVar[type[Section]] = EncoderParams
    laws: ClassVar[Mapping[str, LawBuilder]] = {"dla": _cart_dla, "linear": _cart_linear, "lqr": _cart_lqr}
    observers: ClassVar[Mapping[str, ObserverBuilder]] = {"luenberger": _cart_luenberger}
    limits_model: ClassVar[type[Section]] = LimitParams
    initial_model: ClassVar[type[Section]] = InitialState
    sim_sensors_model: ClassVar[type[Section]] = SimEncoderParams
    #: the config key of the sensors block (the cart's has always been [rig.encoders])
    sensors_key = "encoders"
    #: the simulator runs the cart on its own numba kernel (hw._plant), not the generic RK4
    sim_kernel = "cart"

    def __init__(self, plant: Section, coriolis: str = "physical") -> None:
        assert isinstance(plant, PlantParams)
        super().__init__(plant)
        self.params = CartPendulumParams.from_config(plant)
        self.model = CartPendulumModel(self.params, "appendix" if coriolis == "appendix" else "physical")

    # (2.1)
    def mass_matrix(self, q: FloatArray) -> FloatArray:
        return self.model.mass_matrix(q)

    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        return self.model.coriolis_matrix(q, dq)

    def damping_matrix(self) -> FloatArray:
        return self.model.damping_matrix()

    def gravity_vector(self, q: FloatArray) -> FloatArray:
        return self.model.gravity_vector(q)

    @property
    def input_gain(self) -> float:
        return self.params.a4_n_per_v

    def accelerations(self, q: FloatArray, dq: FloatArray, force: FloatArray) -> FloatArray:
        ddq = self.model.accelerations(q, dq, float(force[0]))
        if force[1] != 0.0:  # a torque on the pendulum (a disturbance): add M⁻¹ [0, τ]
            ddq = ddq + np.linalg.solve(self.mass_matrix(q), np.array([0.0, float(force[1])]))
        return ddq

    def ekf_prediction(self) -> tuple[Any, FloatArray]:
        """The extended Kalman filter's prediction on (5.26) as one compiled call and its parameters
        (:func:`rigs.cart.kernels.predict`, bit for bit :meth:`accelerations` under a force on the cart
        row; controllers.observer_extended uses it)."""
        from rigs.cart import kernels  # numba loads only where a cart's filter runs

        return kernels.predict, kernels.params(self.params)

    def energy_j(self, q: FloatArray, dq: FloatArray) -> float:
        return self.model.energy_j(np.concatenate([q, dq]))

    def linearized(
        self, q0: FloatArray | None = None, u0: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        if q0 is None and u0 is None:
            return self.model.linearized()  # closed form about upright
        return super().linearized(q0, u0)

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
        """(5.32), the cart's stabiliser (rigs.cart.dla.CartStabiliser) with this call's Λ and γ."""
        return CartStabiliser(self.params, (float(lam[0]), float(lam[1])), gamma).u2(q, dq, q_d, dq_d, ddq_d)

    def parameters(self) -> list[Parameter]:
        p = self.plant
        assert isinstance(p, PlantParams)
        src = p.source
        return [
            Parameter("pendulum_mass_kg", p.pendulum_mass_kg, "kg", src),
            Parameter("pendulum_length_m", p.pendulum_length_m, "m", src),
            Parameter(
                "pendulum_inertia_kgm2",
                self.params.pendulum_inertia_kgm2,
                "kg·m²",
                src if p.pendulum_inertia_kgm2 is not None else "m_p l²/3 (5.3)",
            ),
            Parameter("gravity_mps2", p.gravity_mps2, "m/s²", src),
            Parameter("a1_kg", p.a1_kg, "kg", src),
            Parameter("a2_kg", p.a2_kg, "kg", src),
            Parameter("a3_ns_per_m", p.a3_ns_per_m, "N·s/m", src),
            Parameter("a4_n_per_v", p.a4_n_per_v, "N/V" if self.inputs[0].unit == "V" else "N/N", src),
        ]

    def sensor_scales(self, sensors: Section) -> list[SensorScale]:
        assert isinstance(sensors, EncoderParams)
        return [
            SensorScale(sensors.cart_counts_per_m, sensors.cart_zero_counts),
            SensorScale(sensors.pendulum_counts_per_rev / (2.0 * math.pi), sensors.pendulum_zero_counts),
        ]

    def measurement(self, sensors: Section) -> Callable[[Sequence[int]], list[float]]:
        """The encoders, with the cart's own arithmetic (the pendulum's is counts × 2π/rev, as logged)."""
        assert isinstance(sensors, EncoderParams)
        enc = EncoderScale.from_config(sensors)
        cart, pend = enc.cart_position_m, enc.pendulum_angle_rad

        def positions(counts: Sequence[int]) -> list[float]:
            return [cart(counts[0]), pend(counts[1])]

        return positions

    def trajectory(
        self, cfg: Any, limits: Section, max_input: float, base_dir: Any = None, duration_s: float = 60.0
    ) -> Any:
        assert isinstance(limits, LimitParams)
        traj = trajectory_from_config(cfg, base_dir)
        validate_trajectory(traj, limits)
        return SingleAxis(traj)

    def safety_limits(self, safety: Any, balancing: bool) -> list[AxisSafety]:
        """The soft travel limit with braking distance, and the pendulum angle limit in balancing runs."""
        out = [AxisSafety("x", safety.travel_limit_m, "travel", safety.braking_decel_mps2)]
        if balancing:
            out.append(AxisSafety("theta", safety.pendulum_limit_rad, "pendulum"))
        return out + super().safety_limits(safety, balancing)

    def limits(self, limits: Any = None, max_input: float | None = None) -> RigLimits:
        assert isinstance(limits, LimitParams) and max_input is not None
        return RigLimits(
            axes={"x": AxisLimit(limits.travel_m, limits.max_velocity_mps, limits.max_acceleration_mps2)},
            inputs={self.inputs[0].name: max_input},
        )


class IdealCartRig(LabCartRig):
    """The ideal-force cart of Chapter 3 ((3.1), Table 3.1): the command is a force in newtons."""

    name = "ideal-cart"
    title = "ideal-force inverted pendulum cart (Chapter 3; newtons)"
    source = "thesis Chapter 3, (3.1), Tables 3.1–3.2"
    inputs = (Input("force_n", "N", "x", "force on the cart"),)
    plant_model = IdealCartPlant
