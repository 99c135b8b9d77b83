"""A disturbance-estimating observer: the rig's linearised state plus one bias per input, Kalman gain.

Any rig's model ẋ = A x + B u (``linearized()``) is augmented with a lumped input disturbance d, one
entry per input channel in the input's own units (DAQ volts on the lab cart, N on the ideal cart, N·m
elsewhere), entering through the same B and modelled as a random walk:

    ẋ = A x + B (u + w_u + d) + [0; 0; w_a],    ḋ = w_d,    y = C x + v,

with white w_u (``input_noise``, what the frictionless model gets wrong through the input), w_a
(``acceleration_noise``, on each unactuated axis's acceleration: model error the input cannot
explain, e.g. the pendulum's), w_d (``disturbance_walk``, how fast the bias may drift: friction
reversing, a push) and v the sensors' quantisation, variance (count size)²/12 per sensor. The pair is
discretised exactly at the tick (zero-order hold for u, Van Loan for the noise), and the steady-state
Kalman gain L of the *current* estimator

    ẑ⁻ = A_d ẑ + B_d u,    ẑ = ẑ⁻ + L (y − C ẑ⁻)

comes from the discrete algebraic Riccati equation (``scipy.linalg.solve_discrete_are``). The same
update form as the Luenberger observer (controllers/observer.py), so the pipeline drives both alike;
the pipeline subtracts d̂ from the command (docs/observers.md). A gain that cannot be designed — an
augmented state the sensors cannot see, a non-positive noise, a Riccati failure — is a ConfigError.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from controllers.model import FloatArray
from controllers.observer import discretize
from labd.core.errors import ConfigError

#: a PBH test's smallest singular value below this × the matrix scale is a mode the sensors cannot see
UNOBSERVABLE_TOL = 1e-9


def augment(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(F, G) of the state (x, d): ẋ = A x + B (u + d), ḋ = 0 (the random walk's noise-free part)."""
    n2, m = a.shape[0], b.shape[1]
    f = np.zeros((n2 + m, n2 + m))
    f[:n2, :n2] = a
    f[:n2, n2:] = b
    g = np.zeros((n2 + m, m))
    g[:n2] = b
    return f, g


def noise_covariance(
    f: FloatArray,
    b: FloatArray,
    input_noise: float,
    acceleration_noise: float,
    disturbance_walk: float,
    period_s: float,
) -> FloatArray:
    """Q_d of the augmented state over one tick (Van Loan): w_u through B, w_a on the unactuated axes'
    q̈ (the actuated ones come first, rigs/base.py), w_d on each bias."""
    n, m = f.shape[0], b.shape[1]
    n2 = n - m
    k = n2 // 2 - m  # unactuated axes
    gw = np.zeros((n, 2 * m + k))
    gw[:n2, :m] = b
    gw[n2 - k : n2, m : m + k] = np.eye(k)
    gw[n2:, m + k :] = np.eye(m)
    qc = np.diag([input_noise**2] * m + [acceleration_noise**2] * k + [disturbance_walk**2] * m)
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n] = -f
    vl[:n, n:] = gw @ qc @ gw.T
    vl[n:, n:] = f.T
    import scipy.linalg  # at design time, not with the module (see controllers.observer.discretize)

    e = scipy.linalg.expm(vl * period_s)
    qd = e[n:, n:].T @ e[:n, n:]
    return np.asarray(0.5 * (qd + qd.T))


def unobservable_mode(f: FloatArray, c: FloatArray) -> tuple[int, complex, int] | None:
    """(PBH rank, eigenvalue s, index of the state it moves most) of a mode y = C z cannot see, or None.

    Hautus: (F, C) is observable iff rank [sI − F; C] = dim F at every eigenvalue s of F.
    """
    n = f.shape[0]
    scale = max(1.0, float(np.linalg.norm(f, 2)), float(np.linalg.norm(c, 2)))
    for s in np.linalg.eigvals(f):
        pbh = np.vstack([s * np.eye(n) - f, c.astype(complex)])
        _, sv, vh = np.linalg.svd(pbh)
        if sv[-1] < UNOBSERVABLE_TOL * scale:
            rank = int(np.sum(sv >= UNOBSERVABLE_TOL * scale))
            return rank, complex(s), int(np.argmax(np.abs(vh[-1])))
    return None


def kalman_gain(a_d: FloatArray, c: FloatArray, q_d: FloatArray, r: FloatArray) -> FloatArray:
    """Steady-state L = P Cᵀ (C P Cᵀ + R)⁻¹ of the current estimator, P the DARE's a-priori covariance."""
    import scipy.linalg  # at design time, not with the module (see controllers.observer.discretize)

    p = scipy.linalg.solve_discrete_are(a_d.T, c.T, q_d, r)
    gain: FloatArray = np.asarray(p @ c.T @ np.linalg.inv(c @ p @ c.T + r))
    return gain


def _rows_times(rows: Sequence[tuple[float, ...]], v: Sequence[float]) -> list[float]:
    """Each row · v on plain floats, left to right: r₀v₀ + r₁v₁ + … (one rounding per product and per sum,
    no FMA, the same on every CPU). Rows of 8 (the carts: 5 states, 1 input, 2 sensors) are written out,
    4× faster than the loop and bit-identical to it."""
    if len(v) == 8:
        v0, v1, v2, v3, v4, v5, v6, v7 = v
        return [
            r0 * v0 + r1 * v1 + r2 * v2 + r3 * v3 + r4 * v4 + r5 * v5 + r6 * v6 + r7 * v7
            for r0, r1, r2, r3, r4, r5, r6, r7 in rows
        ]
    out = []
    for row in rows:
        acc = row[0] * v[0]
        for j in range(1, len(v)):
            acc += row[j] * v[j]
        out.append(acc)
    return out


class DisturbanceKalmanObserver:
    """(q̂, q̂̇) of any linearised rig and d̂, the lumped input disturbance per input (input units)."""

    def __init__(
        self,
        a: FloatArray,
        b: FloatArray,
        c: FloatArray,
        count_sizes: Sequence[float],
        *,
        input_noise: float,
        acceleration_noise: float,
        disturbance_walk: float,
        period_s: float,
        state_names: Sequence[str] = (),
        where: str = "observer.kalman",
        compiled: bool = True,
    ) -> None:
        a, b, c = (np.asarray(v, dtype=float) for v in (a, b, c))
        self._compiled = compiled  # a wide update as one compiled call (the same sums, bit for bit)
        n2, m, p = a.shape[0], b.shape[1], c.shape[0]
        if period_s <= 0:
            raise ConfigError(f"observer period {period_s} s must be > 0")
        for key, value, unit in (
            ("input_noise", input_noise, "input units·√s"),
            ("acceleration_noise", acceleration_noise, "axis units/s²·√s"),
            ("disturbance_walk", disturbance_walk, "input units/√s"),
        ):
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"{where}.{key}: {value!r} is not > 0 ({unit})")
        if len(count_sizes) != p or any(not (s > 0 and math.isfinite(s)) for s in count_sizes):
            raise ConfigError(
                f"{where}: sensor count sizes {list(count_sizes)} must be {p} finite numbers > 0 "
                "(measured units per count)"
            )
        self.n_states, self.n_disturbances = n2, m
        self.period_s = period_s
        f, g = augment(a, b)
        self.c = np.hstack([c, np.zeros((p, m))])
        names = list(state_names) or [f"state {i}" for i in range(n2 + m)]
        bad = unobservable_mode(f, self.c)
        if bad is not None:
            rank, s, k = bad
            raise ConfigError(
                f"observer.kind = disturbance-kalman: the augmented system ({n2 + m} states) is unobservable "
                f"from the sensors: Hautus rank {rank} < {n2 + m} at the mode s = {s.real:.4g}"
                f"{'' if abs(s.imag) < 1e-12 else f'{s.imag:+.4g}j'} 1/s, mostly {names[k]}"
            )
        self.a_d, self.b_d = discretize(f, g, period_s)
        self.q_d = noise_covariance(f, b, input_noise, acceleration_noise, disturbance_walk, period_s)
        #: quantisation noise: uniform over one count, variance (count size)²/12
        self.r = np.diag([s * s / 12.0 for s in count_sizes])
        try:
            gain = kalman_gain(self.a_d, self.c, self.q_d, self.r)
        except (np.linalg.LinAlgError, ValueError) as err:
            raise ConfigError(f"{where}: the Kalman gain design failed: {err}") from err
        self.set_gain(gain)
        radius = float(np.max(np.abs(np.linalg.eigvals(self.error_matrix()))))
        if not (np.all(np.isfinite(gain)) and radius < 1.0):
            raise ConfigError(
                f"{where}: the Kalman gain design failed: the estimation error's spectral radius is "
                f"{radius:.6g} (must be < 1)"
            )
        self.reset()

    def set_gain(self, gain: FloatArray) -> None:
        """Use gain L (2n + m × p); builds the one update matrix [F G L] of ẑ ← F ẑ + G u + L y."""
        nz, p = self.a_d.shape[0], self.c.shape[0]
        self.gain = np.asarray(gain, dtype=float).reshape(nz, p)
        i_lc = np.eye(nz) - self.gain @ self.c
        self._set_update(np.hstack([i_lc @ self.a_d, i_lc @ self.b_d, self.gain]))

    def _set_update(self, update: FloatArray) -> None:
        self._update = update
        # the tick runs on plain floats: a BLAS matrix-vector product rounds as the CPU's kernel does
        # (FMA or not, its own summation order), so the same matrix gives other estimates on another CPU
        self._rows = [tuple(float(v) for v in row) for row in update]
        self._kernel: Any = None
        if self._compiled and update.shape[1] != 8:  # the carts' 8 columns are written out, as fast
            from controllers import disturbance_observer_kernel  # numba: loaded only where it runs

            self._kernel = disturbance_observer_kernel.rows_times
            self._matrix = np.ascontiguousarray(update, dtype=float)

    @property
    def compiled(self) -> bool:
        """Whether a tick's update is one compiled call (rows wider than the carts' 8 columns)."""
        return self._kernel is not None

    def design_products(self) -> dict[str, FloatArray]:
        """The build-time results the tick reads (controllers.design): [F G L], and A_d, B_d, L."""
        return {"a_d": self.a_d, "b_d": self.b_d, "gain": self.gain, "update": self._update}

    def use_design(self, products: Mapping[str, FloatArray]) -> None:
        """Run on recorded products (controllers.design) instead of this machine's LAPACK results."""
        self.a_d, self.b_d, self.gain = products["a_d"], products["b_d"], products["gain"]
        self._set_update(products["update"])

    def error_matrix(self) -> FloatArray:
        """(I − L C) A_d: the estimation error's one-tick transition matrix."""
        return np.asarray((np.eye(self.a_d.shape[0]) - self.gain @ self.c) @ self.a_d)

    def reset(self) -> None:
        self._z = [0.0] * self.a_d.shape[0]
        self.estimate = [0.0] * self.n_states
        self.disturbance = [0.0] * self.n_disturbances
        self._started = False

    def initialize(self, state: Sequence[float]) -> None:
        """Start from a known (q, q̇); the disturbance estimate keeps its value."""
        self._z[: self.n_states] = [float(v) for v in state]
        self.estimate = [float(v) for v in state]
        self._started = True

    def step(self, measured: Sequence[float], model_input: Sequence[float]) -> list[float]:
        """One tick: predict with the previous tick's model input, correct with this tick's y.

        Returns (q̂, q̂̇); d̂ is in :attr:`disturbance`. The first step after :meth:`reset` starts at the
        measured coordinates, at rest, with d̂ = 0.
        """
        n2 = self.n_states
        if not self._started:
            z = [0.0] * len(self._z)
            for row, y in zip(self.c, measured, strict=True):
                z[int(np.argmax(row))] = float(y)
            self._started = True
        else:
            v = [*self._z, *map(float, model_input), *map(float, measured)]
            if self._kernel is not None:
                z = self._kernel(self._matrix, np.array(v)).tolist()
            else:
                z = _rows_times(self._rows, v)
        self._z = z
        self.estimate = z[:n2]
        self.disturbance = z[n2:]
        return self.estimate


#: the lab's unit words in field names (volts → ``_v``; N·m → ``_nm``)
_UNIT_STEMS = {"V": "v", "N": "n", "N·m": "nm"}


def disturbance_estimate_fields(rig: Any) -> tuple[str, ...]:
    """The disturbance observer's estimate per input, in its units: the cart's ``disturbance_v``, the
    ideal cart's ``disturbance_n``; with several inputs ``disturbance_<input>`` (the rolling wheel's
    ``disturbance_tau_psi_nm``)."""
    if rig.m == 1:
        u = rig.inputs[0]
        return (f"disturbance_{_UNIT_STEMS.get(u.unit, u.name)}",)
    return tuple(f"disturbance_{u.name}" for u in rig.inputs)
