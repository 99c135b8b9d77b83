"""An extended Kalman filter on any rig's nonlinear model (2.1): for a rig that is not held near one
operating point, such as the ball and beam whose ball travels the beam.

Per tick, with the previous estimate x̂ = (q̂, q̂̇), P its covariance, u the previous tick's model input
(the applied command minus the friction feed-forward, as controllers/observer.py) and y the measured
coordinates:

- predict: x̂⁻ = x̂ advanced one period through M(q) q̈ + C(q, q̇) q̇ + C_D q̇ + G(q) = B u (the rig's
  ``dynamics``, RK4 with u held); P⁻ = Φ P Φᵀ + Q with Φ = e^{A T} (to third order) and A = ∂ẋ/∂x at
  x̂ (forward differences): the linearisation at the current estimate, not at a fixed point;
- correct: K = P⁻Cᵀ(C P⁻Cᵀ + R)⁻¹, x̂ = x̂⁻ + K (y + ½Δ − C x̂⁻), P = (I − K C) P⁻ (I − K C)ᵀ + K R Kᵀ.

The stated noise: per axis, white acceleration noise of density σ (axis units/s² per √Hz), so
Q = σ² [[T³/3, T²/2], [T²/2, T]] on (q_i, q̇_i); per sensor, R = σ_y², by default the quantisation's
Δ²/12 with Δ one count. A reading is the last edge passed (hw/encoders.py floors), so the true
coordinate is on average half a count above it: the filter measures from the middle of the count.

For a rig with model kernels the tick after the first is one compiled call
(:mod:`controllers.observer_extended_kernel`, tested equal to the methods here); ``compiled=False``
keeps the readable methods.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from controllers.model import FloatArray
from labd.core.errors import ConfigError


class ExtendedObserver:
    """State estimate (q̂, q̂̇) of a rig by an EKF on its model (2.1), measurements its positions."""

    def __init__(
        self,
        rig: Any,
        period_s: float,
        process_noise: Sequence[float],
        measurement_noise: Sequence[float],
        count_steps: Sequence[float] | None = None,  # one count per sensor: measure from its middle
        substeps: int = 1,
        compiled: bool = True,
    ) -> None:
        n = rig.n
        self.rig = rig
        self.c = np.asarray(rig.measurement_matrix(), dtype=float)
        p = self.c.shape[0]
        if period_s <= 0:
            raise ConfigError(f"observer period {period_s} s must be > 0")
        axes = ", ".join(a.name for a in rig.axes)
        if len(process_noise) != n:
            raise ConfigError(
                f"observer.extended.process_noise: has {len(process_noise)} values; rig {rig.name} needs "
                f"{n}, one per axis ({axes})"
            )
        if len(measurement_noise) != p:
            raise ConfigError(
                f"observer.extended.measurement_noise: has {len(measurement_noise)} values; rig {rig.name} "
                f"needs {p}, one per sensor ({', '.join(s.name for s in rig.sensors)})"
            )
        self.period_s = period_s
        self.substeps = int(substeps)
        self._h = period_s / self.substeps
        t = period_s
        self.q_noise = np.zeros((2 * n, 2 * n))
        for i, sigma in enumerate(process_noise):
            s2 = float(sigma) ** 2
            self.q_noise[i, i] = s2 * t**3 / 3.0
            self.q_noise[i, n + i] = self.q_noise[n + i, i] = s2 * t**2 / 2.0
            self.q_noise[n + i, n + i] = s2 * t
        self.r_noise = np.diag([float(s) ** 2 for s in measurement_noise])
        steps = count_steps if count_steps is not None else [0.0] * p
        self.half_count = np.asarray([0.5 * float(s) for s in steps])
        self._b = np.asarray(rig.input_matrix(), dtype=float)
        self._eye = np.eye(2 * n)
        self._n = n
        self._cov0 = self._start_covariance()  # the exact-states mode re-initialises every tick
        self._kernel: Any = None
        if compiled and hasattr(rig, "model_kernels"):
            from controllers.model_kernels import kernels_for  # numba loads only where a rig has kernels

            kernels = kernels_for(rig)
            if kernels is not None:
                from controllers import observer_extended_kernel
                from controllers.kernel_build import bind

                self._kernel = bind(observer_extended_kernel, {"accelerations": kernels.accelerations})
                self._params = kernels.params
        # a rig without model kernels may compile the prediction alone (the carts: rigs.cart.kernels),
        # bit for bit the methods here; the matrix products stay numpy's
        self._predict: Any = None
        if compiled and self._kernel is None and hasattr(rig, "ekf_prediction"):
            from controllers.model_kernels import own_hook

            self._predict = own_hook(rig, "ekf_prediction", ("accelerations",))
        if self._predict is not None:  # loaded now, while the filter is built, not on a run's first tick
            fn, params = self._predict
            fn(np.zeros(2 * self._n), 0.0, self._h, self.substeps, params)
        self.reset()

    @property
    def compiled(self) -> bool:
        """Whether a tick is the compiled call (the rig has model kernels and ``compiled`` was asked)."""
        return self._kernel is not None

    @classmethod
    def for_rig(cls, rig: Any, scales: Sequence[Any], period_s: float, settings: Any) -> ExtendedObserver:
        """From ``[observer.extended]``; a count of each sensor from its scale (``scales``)."""
        steps = [1.0 / s.counts_per_unit for s in scales]
        r = settings.measurement_noise or [s / np.sqrt(12.0) for s in steps]
        q = settings.process_noise or [1.0] * rig.n
        mid = steps if settings.mid_count else None
        return cls(rig, period_s, q, r, mid, settings.substeps, compiled=settings.compiled)

    def reset(self) -> None:
        self.estimate = [0.0] * (2 * self._n)
        self._x: FloatArray | None = np.zeros(2 * self._n)
        self._cov = np.zeros((2 * self._n, 2 * self._n))
        self._started = False

    def initialize(self, state: Sequence[float]) -> None:
        """Start from a known estimate, known to within the measurement noise.

        The exact-states mode calls this every tick and never steps: the arrays are built from the
        estimate when a step or a reader first needs them."""
        self.estimate = [float(v) for v in state]
        self._x = None
        self._started = True

    def _settle(self) -> FloatArray:
        """The state array, built from an :meth:`initialize` estimate (with the starting covariance)."""
        if self._x is None:
            self._x = np.array(self.estimate)
            self._cov = self._cov0.copy()
        return self._x

    @property
    def covariance(self) -> FloatArray:
        """The estimate's covariance P, a copy (the compiled tick updates the observer's own in place)."""
        self._settle()
        return self._cov.copy()

    def _start_covariance(self) -> FloatArray:
        """Sensed coordinates as well as their sensors tell, the rest (unsensed, rates) to ~1 unit."""
        cov = np.eye(2 * self._n)
        for row, var in zip(self.c, np.diag(self.r_noise), strict=True):
            i = int(np.argmax(row))
            cov[i, i] = var
        return cov

    def _rate(self, x: FloatArray, force: FloatArray) -> FloatArray:
        """ẋ of (2.1) under the generalised force B u (the rig's ``dynamics`` without rebuilding B)."""
        n = self._n
        return np.concatenate((x[n:], self.rig.accelerations(x[:n], x[n:], force)))

    def _advance(self, x: FloatArray, force: FloatArray) -> tuple[FloatArray, FloatArray]:
        """x one period on (RK4, the force B u held) and ẋ at the start (reused by the Jacobian)."""
        h, f = self._h, self._rate
        f0 = f(x, force)
        k1 = f0
        for i in range(self.substeps):
            if i:
                k1 = f(x, force)
            k2 = f(x + 0.5 * h * k1, force)
            k3 = f(x + 0.5 * h * k2, force)
            k4 = f(x + h * k3, force)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x, f0

    def _transition(self, x: FloatArray, force: FloatArray, f0: FloatArray) -> FloatArray:
        """Φ ≈ e^{A T}, A = ∂ẋ/∂x at x: [[0, I], [∂q̈/∂q, ∂q̈/∂q̇]], the lower half by forward differences."""
        n = self._n
        n2 = 2 * n
        a = np.zeros((n2, n2))
        a[:n, n:] = np.eye(n)
        acc = self.rig.accelerations
        for j in range(n2):
            step = 1e-6 * max(1.0, abs(x[j]))
            dx = x.copy()
            dx[j] += step
            a[n:, j] = (acc(dx[:n], dx[n:], force) - f0[n:]) / step
        return self._phi(a)

    def _phi(self, a: FloatArray) -> FloatArray:
        """Φ ≈ e^{A T} to third order."""
        at = a * self.period_s
        at2 = at @ at
        return np.asarray(self._eye + at + at2 / 2.0 + at2 @ at / 6.0)

    def step(self, measured: Sequence[float], model_input: Sequence[float]) -> list[float]:
        """One tick: predict with the previous tick's model input, correct with this tick's measurement."""
        y = np.asarray(measured, dtype=float) + self.half_count
        if not self._started:  # measured coordinates where sensed, the rest at rest
            x = np.zeros(2 * self._n)
            for row, v in zip(self.c, y, strict=True):
                x[int(np.argmax(row))] = v
            self._x = x
            self._cov = self._start_covariance()
            self._started = True
            self.estimate = x.tolist()
            return self.estimate
        force = self._b @ np.asarray(model_input, dtype=float)
        x0 = self._settle()
        if self._kernel is not None:  # the state and covariance are this observer's own arrays
            self._kernel.step_into(
                x0, self._cov, force, y, self.c, self.q_noise, self.r_noise, self._eye, self._n,
                self.period_s, self._h, self.substeps, self._params,
            )  # fmt: skip
            self.estimate = x0.tolist()
            return self.estimate
        if self._predict is not None and not force[1:].any():  # the force on the first row alone
            fn, params = self._predict
            x_pred, _, a = fn(x0, float(force[0]), self._h, self.substeps, params)
            phi = self._phi(a)
        else:
            x_pred, f0 = self._advance(x0, force)
            phi = self._transition(x0, force, f0)
        p_pred = phi @ self._cov @ phi.T + self.q_noise
        c = self.c
        pct = p_pred @ c.T
        gain = np.linalg.solve(c @ pct + self.r_noise, pct.T).T  # K = P⁻Cᵀ S⁻¹ (S symmetric)
        x = x_pred + gain @ (y - c @ x_pred)
        i_kc = self._eye - gain @ c
        cov = i_kc @ p_pred @ i_kc.T + gain @ self.r_noise @ gain.T  # Joseph form: stays symmetric PSD
        self._cov = 0.5 * (cov + cov.T)
        self._x = x
        self.estimate = x.tolist()
        return self.estimate
