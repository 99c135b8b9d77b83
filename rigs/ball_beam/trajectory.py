"""The ball's desired position (3.4), r_d = a₁(1 − cos ωt) + r₀ (the thesis has r₀ = a₁), and its check."""

from __future__ import annotations

import math

from controllers.trajectory import TrajectoryPeaks
from labd.core.errors import TrajectoryError
from rigs.ball_beam.config import BallBeamPlant


class BallCosineTrajectory:
    """r_d(t) = a₁(1 − cos ωt) + r₀ (3.4): from r₀ out to r₀ + 2a₁ and back (Table 3.3: a₁ = r₀ = 0.1 m)."""

    kind = "ball-cosine"

    def __init__(
        self, amplitude_m: float = 0.1, omega_radps: float = 0.3, offset_m: float | None = None
    ) -> None:
        self.amplitude_m = amplitude_m
        self.omega_radps = omega_radps
        self.offset_m = amplitude_m if offset_m is None else offset_m
        self.description = f"r_d = {amplitude_m:g}(1 - cos {omega_radps:g} t) + {self.offset_m:g} m"

    def sample(self, t_s: float) -> tuple[float, float, float]:
        """(r_d m, ṙ_d m/s, r̈_d m/s²) at t_s."""
        a, w = self.amplitude_m, self.omega_radps
        wt = w * t_s
        c = math.cos(wt)
        return a * (1.0 - c) + self.offset_m, a * w * math.sin(wt), a * w * w * c

    def peaks(self) -> TrajectoryPeaks:
        a, w, r0 = self.amplitude_m, abs(self.omega_radps), self.offset_m
        return TrajectoryPeaks(max(abs(r0), abs(r0 + 2.0 * a)), abs(a) * w, abs(a) * w * w)


def validate_ball_trajectory(traj: BallCosineTrajectory, plant: BallBeamPlant) -> TrajectoryPeaks:
    """Refuse a ball path that leaves the beam, or whose ball the motor cannot hold (TrajectoryError).

    Holding the ball at r against gravity needs at least m g |r| of beam torque (the r row of (3.3) at
    rest, carried by the θ row); beyond max_torque_nm the beam cannot be held level enough. Moving it
    along (3.4) needs the beam tilted: the r row with the beam's rates small, 7/5 m r̈ + C_d ṙ = −m g sin θ,
    and for the cosine 7/5 a₁ω² cos ωt + (C_d/m) a₁ω sin ωt peaks at a₁ω √((7/5 ω)² + (C_d/m)²).
    """
    pk = traj.peaks()
    problems = []
    if pk.position_m > plant.beam_half_length_m:
        problems.append(
            f"reaches |r_d| = {pk.position_m:.4g} m, beyond the beam's half length "
            f"{plant.beam_half_length_m:g} m (the ball rolls off)"
        )
    hold = plant.ball_mass_kg * plant.gravity_mps2 * pk.position_m
    if hold > plant.max_torque_nm:
        problems.append(
            f"needs at least {hold:.4g} N·m to hold the ball at {pk.position_m:.4g} m, above the motor "
            f"limit {plant.max_torque_nm:g} N·m"
        )
    a, w = abs(traj.amplitude_m), abs(traj.omega_radps)
    damping = plant.rolling_damping_ns_per_m / plant.ball_mass_kg
    tilt = a * w * math.hypot(1.4 * w, damping) / plant.gravity_mps2  # sin θ the path needs at its peak
    if tilt >= math.sin(plant.max_beam_angle_rad):
        need = "more than a vertical beam" if tilt >= 1.0 else f"{math.asin(tilt):.4g} rad"
        problems.append(
            f"needs the beam tilted {need} to move the ball, beyond max_beam_angle_rad "
            f"{plant.max_beam_angle_rad:g} rad"
        )
    if problems:
        raise TrajectoryError(f"trajectory {traj.description} " + "; ".join(problems))
    return pk
