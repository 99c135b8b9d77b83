"""The simulated rig: its own true plant, friction, amplifier, DAQ, encoders and clock."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import model_validator

from labd.core.section import LARGE, Section, q


class FrictionParams(Section):
    """Drive friction acting on the cart coordinate: Coulomb, breakaway (static) and Stribeck.

    Defaults are assumed values (docs/thesis.md), not measurements: replace them with a friction test.
    Viscous friction is the plant's A3. Sliding: F(v) = sign(v)[F_c + (F_s − F_c)exp(−(v/v_s)²)].
    Sticking (Karnopp): a resting cart stays put while the force needed to hold it — drive force plus
    the swinging pendulum's reaction — is inside (−static_neg_n, static_pos_n); a sliding cart sticks
    when its speed falls to ``stick_band_mps`` (or through zero) with that force below breakaway.
    """

    source: str = q("assumed (docs/thesis.md friction study)", "text")
    enabled: bool = q(True, "bool")
    coulomb_pos_n: float = q(2.5, "newtons, sliding forward", ge=0, le=LARGE)
    coulomb_neg_n: float = q(3.0, "newtons, sliding backward", ge=0, le=LARGE)
    static_pos_n: float = q(4.0, "newtons, breakaway forward", ge=0, le=LARGE)
    static_neg_n: float = q(4.5, "newtons, breakaway backward", ge=0, le=LARGE)
    stribeck_velocity_mps: float = q(0.01, "m/s", gt=0, le=10)
    stick_band_mps: float = q(
        1e-4, "m/s: a cart slowing to this speed below breakaway force sticks", gt=0, le=1
    )

    @model_validator(mode="after")
    def _static_above_coulomb(self) -> FrictionParams:
        if self.static_pos_n < self.coulomb_pos_n:
            raise ValueError(
                f"static_pos_n {self.static_pos_n} is below coulomb_pos_n {self.coulomb_pos_n} (newtons)"
            )
        if self.static_neg_n < self.coulomb_neg_n:
            raise ValueError(
                f"static_neg_n {self.static_neg_n} is below coulomb_neg_n {self.coulomb_neg_n} (newtons)"
            )
        return self


class AmplifierParams(Section):
    """Voltage amplifier between the DAQ and the motor (Advanced Motion Control 25A8K, gain 3)."""

    gain: float = q(3.0, "V/V", gt=0, le=100)
    max_output_v: float = q(28.0, "volts at the motor (30 V supply less headroom; assumed)", gt=0, le=1000)


class DaqParams(Section):
    """DAQ analogue output: range and DAC resolution."""

    range_v: float = q(10.0, "volts, symmetric", gt=0, le=100)
    dac_bits: int = q(12, "bits", ge=1, le=24)


class Disturbance(Section):
    """A generalised force on one axis over a time window (a push): N on a linear axis, N·m on an angle."""

    axis: str = q("x", "axis name (see `labd rigs show`)")
    start_s: float = q(0.0, "s since the run started", ge=0, allow_inf_nan=False)
    end_s: float = q(0.0, "s since the run started", ge=0, allow_inf_nan=False)
    value: float = q(0.0, "N or N·m (the axis's generalised-force unit)", allow_inf_nan=False)

    @model_validator(mode="after")
    def _window(self) -> Disturbance:
        if self.end_s < self.start_s:
            raise ValueError(f"end_s {self.end_s} is before start_s {self.start_s} (s)")
        return self


class SimConfig(Section):
    """The embedded default rig: a simulated motor-chain cart with static friction."""

    plant: Any = None  # the true plant: the rig's plant model (PlantParams for the carts)
    friction: FrictionParams = FrictionParams()
    amplifier: AmplifierParams = AmplifierParams()
    daq: DaqParams = DaqParams()
    encoders: Any = None  # the sensors' grid offsets and noise (SimEncoderParams for the carts)
    initial: Any = None  # the plant's state at configure (InitialState for the carts)
    disturbances: list[Disturbance] = q([], "generalised forces per axis over time windows")
    exact_states: bool = q(
        False, "bool: the backend reports the plant's exact state (studies of the law alone; sim only)"
    )
    clock: Literal["simulated", "host"] = q("simulated", "'simulated' (as fast as possible) or 'host'")
    internal_step_s: float = q(
        2.5e-5,
        "seconds, the plant's RK4 step (the longest; a tick is split into equal steps no longer than this)",
        gt=0,
        le=1e-2,
    )
    transport_delay_ticks: int = q(0, "ticks between a write and its effect", ge=0, le=1)
    on_blocks: bool = q(False, "bool: pendulum locked, cart lifted (system identification)")
