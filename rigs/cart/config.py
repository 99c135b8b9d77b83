"""The carts' config blocks: physical parameters the controllers use, encoders, motion limits, and the
simulated encoders' grid and the plant's initial state."""

from __future__ import annotations

from typing import Literal

from pydantic import model_validator

from labd.core.section import Section, q


class PlantParams(Section):
    """Parameters of model (5.26); also used for the simulator's *true* plant (``sim.plant``)."""

    source: str = q("thesis appendix (DLA sub.vi code)", "text: where these numbers come from")
    pendulum_mass_kg: float = q(0.4802, "kg", gt=0, le=100)  # m_p
    pendulum_length_m: float = q(0.8509, "m", gt=0, le=10)  # l
    gravity_mps2: float = q(9.80093, "m/s^2", gt=0, le=100)  # g
    a1_kg: float = q(10.1206, "kg", ge=0, le=1e12)  # A1: translating mass m_p + m_c + m_m + 4 m_w (Table 5.1)
    a2_kg: float = q(2.8188, "kg", ge=0, le=1e12)  # A2 (5.29): drive inertia reflected to the cart
    a3_ns_per_m: float = q(6.4777, "N*s/m", ge=0, le=1e4)  # A3 (5.30): viscous + back-EMF damping
    a4_n_per_v: float = q(4.9695, "N/V", gt=0, le=1000)  # A4 (5.31) times the amplifier gain (per DAQ volt)
    pendulum_inertia_kgm2: float | None = q(
        None, "kg*m^2 about the pivot; default m_p*l^2/3 (5.3)", gt=0, le=1000
    )
    input: Literal["voltage", "force"] = q(
        "voltage", "'voltage': u is DAQ volts (A4 maps to N); 'force': u is newtons (Chapter 3)"
    )

    @model_validator(mode="after")
    def _mass_matrix_positive(self) -> PlantParams:
        if self.a1_kg + self.a2_kg <= 0:
            raise ValueError("a1_kg + a2_kg must be > 0 (kg): the cart needs a mass")
        if self.a1_kg < self.pendulum_mass_kg:
            # (5.26): A1 = m_p + m_c + m_m + 4 m_w, the translating mass, carries the pendulum's own
            raise ValueError(
                f"a1_kg = {self.a1_kg:g} is less than pendulum_mass_kg = {self.pendulum_mass_kg:g} (kg): "
                "the translating mass A1 includes the pendulum (5.26)"
            )
        return self


class IdealCartPlant(PlantParams):
    """(3.1) of Chapter 3 with Table 3.1's constants: an ideal force input, no drive, no damping."""

    source: str = q(
        "thesis Chapter 3, Table 3.1 (J = m l²/3 = 0.245 kg m², not the table's 0.4: docs/controllers.md)",
        "text: where these numbers come from",
    )
    pendulum_mass_kg: float = q(1.5, "kg", gt=0)
    pendulum_length_m: float = q(0.7, "m", gt=0)
    gravity_mps2: float = q(9.81, "m/s^2", gt=0)
    a1_kg: float = q(5.0, "kg: total mass of pendulum and cart (m̄)", ge=0)
    a2_kg: float = q(0.0, "kg", ge=0)
    a3_ns_per_m: float = q(0.0, "N*s/m: no damping in (3.1)", ge=0)
    a4_n_per_v: float = q(1.0, "N per unit of input: 1 for an ideal force", gt=0)
    pendulum_inertia_kgm2: float | None = q(0.245, "kg*m^2 about the pivot", gt=0)
    input: Literal["voltage", "force"] = q("force", "'force': u is newtons (Chapter 3)")


class EncoderParams(Section):
    """Quadrature encoders: resolution and the count that means zero (upright, centre of travel)."""

    cart_counts_per_m: float = q(20000.0, "counts/m", gt=0, le=1e9)
    pendulum_counts_per_rev: int = q(4096, "counts/rev", gt=0, le=2**31 - 1)
    cart_zero_counts: int = q(0, "counts at cart position 0", ge=-(2**31), le=2**31 - 1)
    pendulum_zero_counts: int = q(0, "counts at pendulum upright", ge=-(2**31), le=2**31 - 1)


class LimitParams(Section):
    """Motion limits a trajectory must respect (checked before anything moves)."""

    travel_m: float = q(0.45, "m either side of the centre", gt=0, le=10)
    max_velocity_mps: float = q(1.0, "m/s", gt=0, le=100)
    max_acceleration_mps2: float = q(5.0, "m/s^2", gt=0, le=1000)


class SimEncoderParams(Section):
    """Where the simulated encoders' quantisation grid sits (fraction of a count), and noise.

    counts = rig zero counts + floor(value·resolution + offset + noise): a position inside count n
    reads n, as a quadrature counter does; an offset of 0.5 rounds to the nearest count instead.
    """

    cart_offset_counts: float = q(0.0, "counts (fractional offset of the cart grid)", ge=-1, le=1)
    pendulum_offset_counts: float = q(0.0, "counts (fractional offset of the pendulum grid)", ge=-1, le=1)
    noise_counts_std: float = q(0.0, "counts, standard deviation of added sensor noise", ge=0, le=1e6)
    seed: int = q(0, "integer seed for the noise (0 … 2³² − 1)", ge=0, le=2**32 - 1)


class InitialState(Section):
    """State of the simulated plant when it is configured."""

    cart_position_m: float = q(0.0, "m", ge=-10, le=10)
    pendulum_angle_rad: float = q(0.0, "rad from upright", ge=-100, le=100)
    cart_velocity_mps: float = q(0.0, "m/s", ge=-100, le=100)
    pendulum_rate_radps: float = q(0.0, "rad/s", ge=-1000, le=1000)
