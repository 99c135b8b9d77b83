"""The one interface every control law implements, and the record layout it writes into.

A law is pure computation: given the state the loop believes (measured positions, observer
velocities), the desired trajectory sample and the tick period, it returns the command in input
units (DAQ volts, or newtons for the Chapter 3 ideal-force cart) and writes its internals into the
per-tick record (``logs.record.CONTROL_FIELDS`` order). Its own state is explicit and reset by
:meth:`Controller.reset`; there are no clocks, no I/O and no globals, so the same inputs always give
bit-identical outputs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from logs.record import CONTROL_FIELDS

#: index of each control field inside ``ControlPipeline.record``
FIELD_INDEX: dict[str, int] = {name: i for i, name in enumerate(CONTROL_FIELDS)}

I_X = FIELD_INDEX["x_m"]
I_THETA = FIELD_INDEX["theta_rad"]
I_X_HAT = FIELD_INDEX["x_hat_m"]
I_DX_HAT = FIELD_INDEX["dx_hat_mps"]
I_THETA_HAT = FIELD_INDEX["theta_hat_rad"]
I_DTHETA_HAT = FIELD_INDEX["dtheta_hat_radps"]
I_X_D = FIELD_INDEX["x_d_m"]
I_DX_D = FIELD_INDEX["dx_d_mps"]
I_DDX_D = FIELD_INDEX["ddx_d_mps2"]
I_THETA_D = FIELD_INDEX["theta_d_rad"]
I_DTHETA_D = FIELD_INDEX["dtheta_d_radps"]
I_DDTHETA_D = FIELD_INDEX["ddtheta_d_radps2"]
I_KD11 = FIELD_INDEX["kd11"]
I_KD12 = FIELD_INDEX["kd12"]
I_KD22 = FIELD_INDEX["kd22"]
I_S1 = FIELD_INDEX["s1"]
I_S2 = FIELD_INDEX["s2"]
I_U1 = FIELD_INDEX["u1"]
I_U2 = FIELD_INDEX["u2"]
I_F1 = FIELD_INDEX["f1"]
I_F2 = FIELD_INDEX["f2"]
I_S_NORM = FIELD_INDEX["s_norm"]
I_C1 = FIELD_INDEX["bound_c1"]
I_C2 = FIELD_INDEX["bound_c2"]
I_C3 = FIELD_INDEX["bound_c3"]
I_DELTA = FIELD_INDEX["bound_delta"]
I_BOUND = FIELD_INDEX["bound_b"]
I_VOLTS_LAW = FIELD_INDEX["volts_law"]
I_VOLTS_FF = FIELD_INDEX["volts_antistiction"]
I_VOLTS_CMD = FIELD_INDEX["volts_cmd"]

#: the slice of the record a law owns (θ_d … bound_b); a law without these quantities leaves them 0
LAW_FIELDS = slice(I_THETA_D, I_BOUND + 1)


class Controller(ABC):
    """A cart control law behind one interface (DLA, the appendix's linear feedback, LQR)."""

    name: str

    @abstractmethod
    def reset(self) -> None:
        """Controller state back to its initial value (K_D = K_Df, θ_d = θ̇_d = 0 for DLA)."""

    @abstractmethod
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
        """The command (input units) for this tick; fills ``record[LAW_FIELDS]``; advances own state.

        Raises :class:`labd.errors.ControllerFault` on a singularity, a non-finite value or a runaway.
        """
