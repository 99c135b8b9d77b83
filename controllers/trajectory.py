"""Desired cart trajectories x_d(t) and their checks against the rig's motion limits.

Every trajectory returns (x_d, ẋ_d, ẍ_d) as plain floats from :meth:`Trajectory.sample` (no numpy on
the per-tick path) and knows its own peak position, velocity and acceleration, so that
:func:`validate_trajectory` can refuse an impossible one before anything moves.
"""

from __future__ import annotations

import bisect
import csv
import errno
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from controllers.config import TrajectoryConfig
from labd.core.errors import TrajectoryError, UnsafeFileError
from labd.core.safefiles import read_file

#: rows a trajectory table may have (the API's own limit, ``api.max_trajectory_points``, is at most this)
MAX_TABLE_ROWS = 100_000
#: bytes a table file may take: 64 a row on average ("123.456789,-0.123456789\r\n" is 25)
MAX_TABLE_BYTES = MAX_TABLE_ROWS * 64


class MotionLimits(Protocol):
    """A single axis's motion limits, as a rig's limits block gives them (SI units)."""

    @property
    def travel_m(self) -> float: ...
    @property
    def max_velocity_mps(self) -> float: ...
    @property
    def max_acceleration_mps2(self) -> float: ...


@dataclass(frozen=True, slots=True)
class TrajectoryPeaks:
    """Largest |x_d|, |ẋ_d|, |ẍ_d| over the whole trajectory (SI units)."""

    position_m: float
    velocity_mps: float
    acceleration_mps2: float


class Trajectory(Protocol):
    """A desired cart position history."""

    description: str

    def sample(self, t_s: float) -> tuple[float, float, float]:
        """(x_d m, ẋ_d m/s, ẍ_d m/s²) at time t_s (s since the run started)."""
        ...

    def peaks(self) -> TrajectoryPeaks: ...


class CosineTrajectory:
    """x_d = a(1 − cos ωt): the thesis's test path (Table 5.2, Chapter 3)."""

    def __init__(self, amplitude_m: float, omega_radps: float) -> None:
        self.amplitude_m = amplitude_m
        self.omega_radps = omega_radps
        self.description = f"x_d = {amplitude_m:g}(1 - cos {omega_radps:g} t) m"

    def sample(self, t_s: float) -> tuple[float, float, float]:
        a, w = self.amplitude_m, self.omega_radps
        wt = w * t_s
        c = math.cos(wt)
        return a * (1.0 - c), a * w * math.sin(wt), a * w * w * c

    def peaks(self) -> TrajectoryPeaks:
        a, w = abs(self.amplitude_m), self.omega_radps
        return TrajectoryPeaks(2.0 * a, a * w, a * w * w)


class _PointToPoint:
    """A move from start_m to target_m over move_s after delay_s, x = x0 + Δ·s(τ), τ = (t − delay)/move_s.

    Subclasses give the normalised shape s(τ) with its derivatives, and the peaks of |s′| and |s″|.
    """

    kind = "move"
    peak_ds = 1.0
    peak_dds = 1.0

    def __init__(self, start_m: float, target_m: float, move_s: float, delay_s: float = 0.0) -> None:
        self.start_m, self.target_m, self.move_s, self.delay_s = start_m, target_m, move_s, delay_s
        self.description = f"{self.kind} {start_m:g} → {target_m:g} m in {move_s:g} s after {delay_s:g} s"

    @staticmethod
    def shape(tau: float) -> tuple[float, float, float]:
        """(s, ds/dτ, d²s/dτ²) for 0 < τ < 1."""
        return tau, 1.0, 0.0

    def sample(self, t_s: float) -> tuple[float, float, float]:
        tau = (t_s - self.delay_s) / self.move_s
        if tau <= 0.0:
            return self.start_m, 0.0, 0.0
        if tau >= 1.0:
            return self.target_m, 0.0, 0.0
        d, T = self.target_m - self.start_m, self.move_s
        s, ds, dds = self.shape(tau)
        return self.start_m + d * s, d / T * ds, d / (T * T) * dds

    def peaks(self) -> TrajectoryPeaks:
        d, T = abs(self.target_m - self.start_m), self.move_s
        return TrajectoryPeaks(
            max(abs(self.start_m), abs(self.target_m)), self.peak_ds * d / T, self.peak_dds * d / (T * T)
        )


class SmoothStepTrajectory(_PointToPoint):
    """A cycloidal step: s = τ − sin(2πτ)/2π, so velocity and acceleration start and end at 0 (C²)."""

    kind = "smooth step"
    peak_ds = 2.0
    peak_dds = 2.0 * math.pi

    @staticmethod
    def shape(tau: float) -> tuple[float, float, float]:
        w = 2.0 * math.pi * tau
        return tau - math.sin(w) / (2.0 * math.pi), 1.0 - math.cos(w), 2.0 * math.pi * math.sin(w)


class MinimumJerkTrajectory(_PointToPoint):
    """Minimum-jerk point-to-point move: s = 10τ³ − 15τ⁴ + 6τ⁵."""

    kind = "minimum jerk"
    peak_ds = 1.875  # at τ = 1/2
    peak_dds = 10.0 / math.sqrt(3.0)  # at τ = 1/2 ∓ √3/6

    @staticmethod
    def shape(tau: float) -> tuple[float, float, float]:
        t2 = tau * tau
        return (
            t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2),
            30.0 * t2 * (1.0 - tau) ** 2,
            60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau),
        )


class TableTrajectory:
    """x_d from a table (t_s, x_m), interpolated by a clamped cubic spline (ẋ_d = 0 at both ends).

    Before the first row the first position holds, after the last row the last one.
    """

    def __init__(self, t_s: np.ndarray, x_m: np.ndarray, description: str = "table") -> None:
        from scipy.interpolate import CubicSpline

        t = np.asarray(t_s, dtype=float)
        x = np.asarray(x_m, dtype=float)
        if t.ndim != 1 or t.shape != x.shape or t.size < 2:
            raise TrajectoryError("a trajectory table needs at least two rows of (t_s, x_m)")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
            raise TrajectoryError("a trajectory table contains a non-finite value")
        if np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0))
            raise TrajectoryError(f"trajectory table times must increase: row {i + 2} has t_s = {t[i + 1]:g}")
        spline = CubicSpline(t, x, bc_type="clamped")
        self._knots: list[float] = t.tolist()
        self._coef: list[tuple[float, float, float, float]] = [
            (float(c[0]), float(c[1]), float(c[2]), float(c[3])) for c in spline.c.T
        ]
        self._x_first, self._x_last = float(x[0]), float(x[-1])
        self._peaks = _spline_peaks(self._knots, self._coef)
        self.description = description

    @classmethod
    def from_csv(cls, path: str | Path) -> TableTrajectory:
        """Read a CSV with a header row naming columns ``t_s`` and ``x_m``.

        The file must be a regular file (not a link, FIFO or device: ``labd.core.safefiles``) of at most
        :data:`MAX_TABLE_BYTES`, so no name on the command line can make the run read forever.
        """
        p = Path(path)
        where = f"trajectory.csv_path = {str(p)[-60:]!r}"
        try:
            data = read_file(p, max_bytes=MAX_TABLE_BYTES)
        except UnsafeFileError as err:
            if err.errno == errno.ENOENT:
                raise TrajectoryError(f"trajectory CSV {p} does not exist") from None
            raise TrajectoryError(f"{where}: {err} (a table is a regular file of at most "
                                  f"{MAX_TABLE_BYTES} bytes)") from None  # fmt: skip
        except OSError as err:
            raise TrajectoryError(f"{where}: cannot be read: {err.strerror or err}") from None
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise TrajectoryError(f"{where}: not UTF-8 text") from None
        reader = csv.DictReader(io.StringIO(text, newline=""))
        try:
            fields = reader.fieldnames or []
            if "t_s" not in fields or "x_m" not in fields:
                raise TrajectoryError(f"{p}: the CSV needs columns t_s and x_m (found {fields})")
            rows = [(row["t_s"], row["x_m"]) for row in reader]
        except csv.Error as err:
            raise TrajectoryError(f"{where}: not valid CSV ({err})") from None
        if len(rows) > MAX_TABLE_ROWS:
            raise TrajectoryError(f"{where}: {len(rows)} rows, more than the {MAX_TABLE_ROWS} allowed")
        try:
            t = np.array([float(a) for a, _ in rows])
            x = np.array([float(b) for _, b in rows])
        except (TypeError, ValueError) as err:
            raise TrajectoryError(f"{p}: a t_s or x_m value is not a number ({err})") from err
        return cls(t, x, description=f"table {p.name} ({len(rows)} rows)")

    def sample(self, t_s: float) -> tuple[float, float, float]:
        k = self._knots
        if t_s <= k[0]:
            return self._x_first, 0.0, 0.0
        if t_s >= k[-1]:
            return self._x_last, 0.0, 0.0
        i = bisect.bisect_right(k, t_s) - 1
        c3, c2, c1, c0 = self._coef[i]
        h = t_s - k[i]
        return (
            ((c3 * h + c2) * h + c1) * h + c0,
            (3.0 * c3 * h + 2.0 * c2) * h + c1,
            6.0 * c3 * h + 2.0 * c2,
        )

    def peaks(self) -> TrajectoryPeaks:
        return self._peaks


def _spline_peaks(knots: list[float], coef: list[tuple[float, float, float, float]]) -> TrajectoryPeaks:
    """Exact extremes of a piecewise cubic: ends of each piece plus the roots of its derivatives."""
    px = pv = pa = 0.0
    for i, (c3, c2, c1, c0) in enumerate(coef):
        h_end = knots[i + 1] - knots[i]
        cand_x = [0.0, h_end]
        # x' = 3c3 h² + 2c2 h + c1 = 0
        if c3 != 0.0:
            disc = 4.0 * c2 * c2 - 12.0 * c3 * c1
            if disc >= 0.0:
                sq = math.sqrt(disc)
                cand_x += [(-2.0 * c2 - sq) / (6.0 * c3), (-2.0 * c2 + sq) / (6.0 * c3)]
        elif c2 != 0.0:
            cand_x.append(-c1 / (2.0 * c2))
        cand_v = [0.0, h_end] + ([-c2 / (3.0 * c3)] if c3 != 0.0 else [])
        for h in cand_x:
            if 0.0 <= h <= h_end:
                px = max(px, abs(((c3 * h + c2) * h + c1) * h + c0))
        for h in cand_v:
            if 0.0 <= h <= h_end:
                pv = max(pv, abs((3.0 * c3 * h + 2.0 * c2) * h + c1))
        pa = max(pa, abs(2.0 * c2), abs(6.0 * c3 * h_end + 2.0 * c2))
    return TrajectoryPeaks(px, pv, pa)


class SingleAxis:
    """A one-axis trajectory as the pipeline's (positions, velocities, accelerations) of specified axes."""

    def __init__(self, trajectory: Trajectory) -> None:
        self.trajectory = trajectory
        self.description = trajectory.description
        self._sample = trajectory.sample

    def sample(self, t_s: float) -> tuple[tuple[float], tuple[float], tuple[float]]:
        p, v, a = self._sample(t_s)
        return (p,), (v,), (a,)

    def peaks(self) -> TrajectoryPeaks:
        return self.trajectory.peaks()


def trajectory_from_config(cfg: TrajectoryConfig, base_dir: Path | None = None) -> Trajectory:
    """Build the configured trajectory (a relative CSV path is taken relative to ``base_dir``)."""
    if cfg.kind == "cosine":
        return CosineTrajectory(cfg.amplitude_m, cfg.omega_radps)
    if cfg.kind == "smooth_step":
        return SmoothStepTrajectory(cfg.start_m, cfg.target_m, cfg.move_s, cfg.delay_s)
    if cfg.kind == "min_jerk":
        return MinimumJerkTrajectory(cfg.start_m, cfg.target_m, cfg.move_s, cfg.delay_s)
    if cfg.points is not None:  # a table given as data (over the API: never a path a client chose)
        table = np.asarray(cfg.points, dtype=float)
        return TableTrajectory(table[:, 0], table[:, 1], description=f"table of {len(table)} points")
    if cfg.csv_path is None:
        raise TrajectoryError("trajectory.kind = 'csv' needs trajectory.points or trajectory.csv_path")
    path = Path(cfg.csv_path)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    return TableTrajectory.from_csv(path)


def validate_trajectory(traj: Trajectory, limits: MotionLimits) -> TrajectoryPeaks:
    """Refuse a trajectory beyond the rig's travel, velocity or acceleration limit (TrajectoryError)."""
    pk = traj.peaks()
    problems = []
    if pk.position_m > limits.travel_m:
        problems.append(
            f"reaches position |x_d| = {pk.position_m:.4g} m, beyond the travel limit {limits.travel_m:g} m"
        )
    if pk.velocity_mps > limits.max_velocity_mps:
        problems.append(
            f"needs velocity |ẋ_d| = {pk.velocity_mps:.4g} m/s, above the limit "
            f"{limits.max_velocity_mps:g} m/s"
        )
    if pk.acceleration_mps2 > limits.max_acceleration_mps2:
        problems.append(
            f"needs acceleration |ẍ_d| = {pk.acceleration_mps2:.4g} m/s², above the limit "
            f"{limits.max_acceleration_mps2:g} m/s²"
        )
    if problems:
        raise TrajectoryError(f"trajectory {traj.description} " + "; ".join(problems))
    return pk
