"""The figure-eight path (4.6)–(4.7) and the wheel's desired angles along it (4.4)–(4.5), (4.1).

    x_d = r sin ωt,  y_d = r sin ωt cos ωt   (so x_d⁴ = r²(x_d² − y_d²), (4.6))
    φ_d = atan2(ẏ_d, ẋ_d) (4.4), kept continuous: a plain arctan(ẏ_d/ẋ_d) jumps by π where ẋ_d = 0
    ψ̇_d = (ẋ_d cos φ_d + ẏ_d sin φ_d)/R = v/R (4.5), v = √(ẋ_d² + ẏ_d²) > 0 along this path
    θ_d from the φ row of (4.1) along the path (scheme 1):
        3/2 sin θ ψ̈_d + (6 − 5 cos²θ)/4 φ̈_d + ½ cos θ (ψ̇_d + 5 sin θ φ̇_d) θ̇ = 0

ψ_d, φ_d's branch and θ_d are integrated once, at construction, to a tight tolerance (ψ_d has no
closed form); θ̈_d is the time derivative of the φ row, solved for θ̈ (no numerical differencing).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from controllers.trajectory import TrajectoryPeaks
from labd.core.errors import TrajectoryError
from labd.core.memo import remembered
from rigs.base import FloatArray


class FigureEightPath:
    """(q_d, q̇_d, q̈_d) of (ψ, θ, φ) along the figure eight of Table 4.1 (r = 10 m, ω = 0.5 rad/s)."""

    kind = "figure-eight"
    GRID_S = 0.002

    def __init__(
        self,
        size_m: float = 10.0,
        omega_radps: float = 0.5,
        wheel_radius_m: float = 0.5,
        duration_s: float = 30.0,
        theta0_rad: float = 0.0,
    ) -> None:
        if not (size_m > 0 and omega_radps > 0 and wheel_radius_m > 0 and duration_s > 0):
            raise TrajectoryError(
                f"figure eight needs size_m, omega_radps, wheel_radius_m, duration_s > 0; got {size_m}, "
                f"{omega_radps}, {wheel_radius_m}, {duration_s}"
            )
        self.size_m, self.omega_radps, self.wheel_radius_m = size_m, omega_radps, wheel_radius_m
        self.duration_s = duration_s
        # _derivs' constant factors for the tick's _plane_rates
        r, w = size_m, omega_radps
        a, b, w2 = r, 0.5 * r, 2 * w
        self._kx = (a * w, -a * w**2, -a * w**3, a * w**4)
        self._ky = (b * w2, -b * w2**2, -b * w2**3, b * w2**4)
        self.description = (
            f"figure eight x_d = {size_m:g} sin {omega_radps:g}t, y_d = x_d cos {omega_radps:g}t"
        )
        self.theta0_rad = theta0_rad
        # the table depends on these numbers and this module only: remembered between commands
        # (labd.core.memo), a run's start neither integrates θ_d again nor loads scipy's integrators
        key = [size_m, omega_radps, wheel_radius_m, duration_s, theta0_rad, self.GRID_S]
        table = remembered("figure-eight", key, self._tabulate, code=("rigs/rolling_wheel/path.py",))
        self._ts: list[float] = table["ts"].tolist()
        self._z: list[list[float]] = table["z"].tolist()
        self._dz: list[list[float]] = table["dz"].tolist()

    @functools.cached_property
    def _solution(self) -> Any:
        """(ψ_d, φ_d, θ_d) integrated with dense output: ψ̇_d = v/R, φ̇_d = curvature·v, θ̇_d from the φ
        row of (4.1) (on first use: a remembered table needs none)."""
        _, _, phi0 = self._planar(0.0)
        z0 = np.array([0.0, math.atan2(phi0[1], phi0[0]), self.theta0_rad])
        from scipy.integrate import solve_ivp  # when a path is built, not when the rig is described

        sol = solve_ivp(
            self._rates,
            (0.0, self.duration_s),
            z0,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
            dense_output=True,
        )
        if not sol.success:
            raise TrajectoryError(f"figure eight: θ_d did not integrate ({sol.message})")
        return sol

    def _tabulate(self) -> dict[str, FloatArray]:
        """A cubic Hermite table of (ψ_d, φ_d, θ_d) with their exact rates: per-sample cost without the
        dense-output call; error ≤ h⁴/384·max|z⁗| ≈ 1e-11 rad at h = 2 ms."""
        steps = math.ceil(self.duration_s / self.GRID_S)
        ts = np.linspace(0.0, steps * self.GRID_S, steps + 1)
        ts[-1] = min(ts[-1], self.duration_s)
        zs = self._solution.sol(ts).T
        dz = np.array([self._rates(float(t), z) for t, z in zip(ts, zs, strict=True)]).reshape(-1, 3)
        return {"ts": ts, "z": zs, "dz": dz}

    # --- the plane ---------------------------------------------------------------------------------
    def _derivs(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(x, ẋ, ẍ, x⃛, x⁗) and the same for y at t."""
        r, w = self.size_m, self.omega_radps
        sx, cx = math.sin(w * t), math.cos(w * t)
        sy, cy = math.sin(2 * w * t), math.cos(2 * w * t)
        a, b = r, 0.5 * r
        w2 = 2 * w
        xs = (a * sx, a * w * cx, -a * w**2 * sx, -a * w**3 * cx, a * w**4 * sx)
        ys = (b * sy, b * w2 * cy, -b * w2**2 * sy, -b * w2**3 * cy, b * w2**4 * sy)
        return xs, ys

    def _plane_rates(self, t: float) -> tuple[float, float, float, float, float, float, float, float]:
        """(ẋ, ẍ, x⃛, x⁗, ẏ, ÿ, y⃛, y⁗) at t: :meth:`_derivs`' arithmetic, its constant factors from
        ``__init__`` (each the product its expression forms first, so the same bits; tested)."""
        w = self.omega_radps
        sx, cx = math.sin(w * t), math.cos(w * t)
        sy, cy = math.sin(2 * w * t), math.cos(2 * w * t)
        kx1, kx2, kx3, kx4 = self._kx
        ky1, ky2, ky3, ky4 = self._ky
        return kx1 * cx, kx2 * sx, kx3 * cx, kx4 * sx, ky1 * cy, ky2 * sy, ky3 * cy, ky4 * sy

    def _planar(
        self, t: float
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float]]:
        """(ψ̇, ψ̈, ψ⃛), (φ̇, φ̈, φ⃛) and (ẋ, ẏ) from the plane's derivatives (v > 0 always here)."""
        dx, ddx, d3x, d4x, dy, ddy, d3y, d4y = self._plane_rates(t)
        d = dx * dx + dy * dy  # v²
        v = math.sqrt(d)
        dd = 2.0 * (dx * ddx + dy * ddy)
        ddd = 2.0 * (ddx * ddx + dx * d3x + ddy * ddy + dy * d3y)
        dv = 0.5 * dd / v
        ddv = (0.5 * ddd - dv * dv) / v
        big_r = self.wheel_radius_m
        num = dx * ddy - dy * ddx  # φ̇ = num / v²
        dnum = dx * d3y - dy * d3x
        ddnum = ddx * d3y + dx * d4y - ddy * d3x - dy * d4x
        dphi = num / d
        ddphi = dnum / d - num * dd / (d * d)
        d3phi = ddnum / d - 2.0 * dnum * dd / d**2 - num * ddd / d**2 + 2.0 * num * dd * dd / d**3
        return (v / big_r, dv / big_r, ddv / big_r), (dphi, ddphi, d3phi), (dx, dy)

    @staticmethod
    def _theta_rates(
        th: float, psi: tuple[float, float, float], phi: tuple[float, float, float]
    ) -> tuple[float, float]:
        """(θ̇, θ̈) from the φ row of (4.1) and its time derivative."""
        s, c = math.sin(th), math.cos(th)
        dpsi, ddpsi, d3psi = psi
        dphi, ddphi, d3phi = phi
        coef = 0.5 * c * (dpsi + 5.0 * s * dphi)
        dth = -(1.5 * s * ddpsi + (6.0 - 5.0 * c * c) / 4.0 * ddphi) / coef
        # d/dt of 3/2 s ψ̈ + (6 − 5c²)/4 φ̈ + ½ c (ψ̇ + 5 s φ̇) θ̇ = 0, solved for θ̈
        rest = (
            1.5 * c * dth * ddpsi
            + 1.5 * s * d3psi
            + 2.5 * c * s * dth * ddphi
            + (6.0 - 5.0 * c * c) / 4.0 * d3phi
            + 0.5
            * (-s * dth * (dpsi + 5.0 * s * dphi) + c * (ddpsi + 5.0 * c * dth * dphi + 5.0 * s * ddphi))
            * dth
        )
        return dth, -rest / coef

    def _rates(self, t: float, z: FloatArray) -> FloatArray:
        psi, phi, _ = self._planar(t)
        return np.array([psi[0], phi[0], self._theta_rates(float(z[2]), psi, phi)[0]])

    # --- samples -----------------------------------------------------------------------------------
    def _check(self, t_s: float) -> None:
        if not 0.0 <= t_s <= self.duration_s:
            raise TrajectoryError(
                f"figure eight sampled at t = {t_s:g} s, outside its 0…{self.duration_s:g} s "
                "(build it with a longer duration_s)"
            )

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(q_d, q̇_d, q̈_d) of (ψ, θ, φ) in rad, rad/s, rad/s² at t_s."""
        q, dq, ddq = self.sample_values(t_s)
        return np.array(q), np.array(dq), np.array(ddq)

    def sample_values(self, t_s: float) -> tuple[list[float], list[float], list[float]]:
        """:meth:`sample` as float lists (the tick's form: three small arrays cost more than the path)."""
        self._check(t_s)
        psi, phi, vel = self._planar(t_s)
        z = self._table(t_s)
        dth, ddth = self._theta_rates(z[2], psi, phi)
        # φ_d = atan2(ẏ_d, ẋ_d) on the branch the integral of φ̇_d has reached (continuous)
        a = math.atan2(vel[1], vel[0])
        phi_d = a + 2.0 * math.pi * round((z[1] - a) / (2.0 * math.pi))
        return [z[0], z[2], phi_d], [psi[0], dth, phi[0]], [psi[1], ddth, phi[1]]

    def _table(self, t_s: float) -> tuple[float, float, float]:
        """(ψ_d, φ_d integral, θ_d) at t_s by cubic Hermite interpolation of the table."""
        ts = self._ts
        i = min(int(t_s / self.GRID_S), len(ts) - 2)
        h = ts[i + 1] - ts[i]
        tau = (t_s - ts[i]) / h
        t2, t3 = tau * tau, tau * tau * tau
        h00, h10, h01, h11 = 2 * t3 - 3 * t2 + 1, (t3 - 2 * t2 + tau) * h, -2 * t3 + 3 * t2, (t3 - t2) * h
        (a0, a1, a2), (b0, b1, b2) = self._z[i], self._z[i + 1]
        (c0, c1, c2), (e0, e1, e2) = self._dz[i], self._dz[i + 1]
        return (
            h00 * a0 + h10 * c0 + h01 * b0 + h11 * e0,
            h00 * a1 + h10 * c1 + h01 * b1 + h11 * e1,
            h00 * a2 + h10 * c2 + h01 * b2 + h11 * e2,
        )

    def xy(self, t_s: float) -> tuple[float, float]:
        """The desired contact point (x_d, y_d) m (4.7)."""
        r, w = self.size_m, self.omega_radps
        return r * math.sin(w * t_s), r * math.sin(w * t_s) * math.cos(w * t_s)

    def peaks(self, samples: int = 2001) -> TrajectoryPeaks:
        """Largest |θ_d| (the tilt: the only bounded angle), |ψ̇_d| and |ψ̈_d| over the duration."""
        ts = np.linspace(0.0, self.duration_s, samples)
        pk = [self.sample(float(t)) for t in ts]
        return TrajectoryPeaks(
            max(abs(p[0][1]) for p in pk), max(abs(p[1][0]) for p in pk), max(abs(p[2][0]) for p in pk)
        )


@functools.lru_cache(maxsize=8)
def figure_eight(
    size_m: float, omega_radps: float, wheel_radius_m: float, duration_s: float
) -> FigureEightPath:
    """The path of these parameters, built once: a run's validation, the run and its replay share it
    (integrating θ_d over a minute takes about half a second; the path never changes once built)."""
    return FigureEightPath(size_m, omega_radps, wheel_radius_m, duration_s)
