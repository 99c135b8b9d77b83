"""The ball and beam's config blocks: the plant's constants (thesis (3.3), Table 3.3) and its two sensors."""

from __future__ import annotations

import math

import numpy as np

from labd.core.section import Section, q
from rigs.base import (
    FloatArray,
)


class BallBeamPlant(Section):
    """Constants of (3.3) (Table 3.3) and the rig's limits; also the simulator's true plant."""

    source: str = q("thesis Table 3.3 (limits: labd's assumption)", "text: where these numbers come from")
    beam_inertia_kgm2: float = q(0.4, "kg*m^2", gt=0)  # Ī, the beam about its pivot
    ball_mass_kg: float = q(1.5, "kg", gt=0)  # m
    ball_radius_m: float = q(0.02, "m", gt=0)  # R_o
    rolling_damping_ns_per_m: float = q(0.16, "N*s/m", ge=0)  # C_d
    gravity_mps2: float = q(9.81, "m/s^2", gt=0)  # g
    beam_half_length_m: float = q(0.5, "m from the pivot to either end (the ball rolls off beyond)", gt=0)
    max_beam_angle_rad: float = q(0.35, "rad either side of level", gt=0)
    max_torque_nm: float = q(10.0, "N*m, the motor's limit", gt=0)


class BallBeamSensors(Section):
    """The beam's quadrature encoder and the ball's analog position sensor (raw counts → q)."""

    beam_counts_per_rev: int = q(4096, "counts/rev", gt=0)
    beam_zero_counts: int = q(0, "counts at a level beam")
    ball_counts_per_m: float = q(4096.0, "counts/m (ADC counts along the beam)", gt=0)
    ball_zero_counts: int = q(2048, "counts with the ball at the pivot")

    def positions(self, beam_counts: int, ball_counts: int) -> FloatArray:
        """q = (θ rad, r m) from the raw counts."""
        theta = 2.0 * math.pi * (beam_counts - self.beam_zero_counts) / self.beam_counts_per_rev
        return np.array([theta, (ball_counts - self.ball_zero_counts) / self.ball_counts_per_m])
