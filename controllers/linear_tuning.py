"""The DLA law's linearised closed loop, and a search of its constants on it (``labd tune-linear``).

The loop is linearised as it runs: one tick of the actual law (the generic :class:`DlaLaw`, with the
integral action when it is on) on the plant's zero-order-hold discretisation of
:meth:`rigs.base.RigModel.linearized`, about the rig's operating point with the reference held there.
The Jacobian of that tick map comes from central differences, so nothing about the law is written
twice. The state is the plant's (q, q̇), the law's generated desired history of the unspecified axes
(θ_d, θ̇_d on the cart) and z_I. K_D is held at K_Df: its own modes are either β-fast or the neutral
direction of (2.20) that the robust variant's guard bounds (docs/thesis.md), never the tracking speed.

Poles are reported in continuous time, s = ln(z)/T, with damping ζ = −Re s/|s|; the gains are
∂u/∂(q, q̇) of the law at the operating point (input units per state unit). :func:`search` places the
slowest pole as far left as possible over Λ, K_Df (through a Cholesky factor, so it stays positive
definite), γ and α₁ — β unchanged — subject to ζ ≥ ``min_damping`` on every pole, |∂u/∂·| within
``max_gains`` and K_Df's (2.19) pivot ratio at the operating point ≥ ``min_pivot_ratio``, with scipy's
differential evolution (docs/tuning.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from controllers.base import ControlLayout
from controllers.config import DlaParams
from controllers.integral import IntegralAction
from controllers.laws import dla_law
from controllers.model import FloatArray
from controllers.tuning_config import TuneLinearConfig
from labd.core.errors import ConfigError, ControllerFault

#: 1/s: a pole with Re above this is unstable (within it: on the axis, to finite-difference accuracy)
MARGINAL_PER_S = 1e-6


@dataclass(frozen=True)
class LinearisedLoop:
    """The closed loop linearised about the operating point."""

    states: tuple[str, ...]
    poles_per_s: FloatArray  # complex, continuous time, sorted slowest first
    damping: FloatArray  # ζ per pole
    gains: FloatArray  # (m, 2n): ∂u/∂(q, q̇)
    gain_names: tuple[str, ...]
    period_s: float
    pivot_ratio: float  # of (2.19) at the operating point with K_D = K_Df (0 at the singularity)
    matrix: FloatArray  # the tick map's Jacobian: state(k + 1) = matrix @ state(k), in ``states`` order

    @property
    def slowest(self) -> complex:
        return complex(self.poles_per_s[0])

    @property
    def stable(self) -> bool:
        return bool(np.all(self.poles_per_s.real < 0))

    @property
    def min_damping(self) -> float:
        return float(np.min(self.damping))


def _controller(rig: Any, dla: DlaParams, period_s: float) -> tuple[Any, Any, int]:
    """The generic law (plus integral action) for the linearisation, and its DlaLaw and extras count."""
    dla_ctrl = dla_law(rig, SimpleNamespace(dla=dla), period_s)  # the generic law, whatever the rig's own
    inner = dla_ctrl.law
    n_spec = len(rig.specified_indices)
    if dla.integral_gain_per_s > 0:
        layout = ControlLayout(rig.n, rig.m, n_spec)
        # the loop as it tracks: the reference is held still here, so its rest fraction is left out
        law = IntegralAction.from_dla(
            dla_ctrl, dla, layout=layout, specified=rig.specified_indices, saturation=math.inf,
            slots=layout.extra, rest_fraction=1.0,
        )  # fmt: skip
        return law, inner, n_spec
    return dla_ctrl, inner, 0


def discretised_plant(rig: Any, period_s: float) -> tuple[FloatArray, FloatArray]:
    """(Φ, Γ): the zero-order-hold discretisation of the rig's linearisation at tick ``period_s``."""
    from scipy.linalg import expm

    n, m = rig.n, rig.m
    a, b = rig.linearized()
    blk = np.zeros((2 * n + m, 2 * n + m))
    blk[: 2 * n, : 2 * n], blk[: 2 * n, 2 * n :] = a, b
    ad = expm(blk * period_s)
    return ad[: 2 * n, : 2 * n], ad[: 2 * n, 2 * n :]


def linearise(
    rig: Any, dla: DlaParams, period_s: float, plant: tuple[FloatArray, FloatArray] | None = None
) -> LinearisedLoop:
    """The DLA closed loop of ``rig`` with constants ``dla`` at tick ``period_s``, linearised
    (``plant``: a :func:`discretised_plant` already computed)."""
    n, m = rig.n, rig.m
    ctrl, inner, n_int = _controller(rig, dla, period_s)
    phi, gam = plant if plant is not None else discretised_plant(rig, period_s)
    q0, u0 = rig.operating_point()
    spec = list(rig.specified_indices)
    k_u = len(inner.q_d_u)
    desired = ([float(q0[i]) for i in spec], [0.0] * len(spec), [0.0] * len(spec))
    record = [0.0] * ControlLayout(n, m, n_int).size
    ctrl.reset()
    z0 = np.concatenate([np.zeros(2 * n), inner.q_d_u, inner.dq_d_u, np.zeros(n_int)])

    def tick(z: FloatArray) -> tuple[FloatArray, FloatArray]:
        ctrl.reset()
        inner.q_d_u = z[2 * n : 2 * n + k_u].copy()
        inner.dq_d_u = z[2 * n + k_u : 2 * n + 2 * k_u].copy()
        if n_int:
            ctrl.set_state(z[2 * n + 2 * k_u :])
        qv = q0 + z[:n]
        u = np.asarray(ctrl.update(list(qv), list(z[n : 2 * n]), desired, period_s, record), float)
        x_next = phi @ z[: 2 * n] + gam @ (u - u0)
        law_next = [inner.q_d_u, inner.dq_d_u] + ([np.asarray(ctrl.state())] if n_int else [])
        return np.concatenate([x_next, *law_next]), u

    size = len(z0)
    jac = np.zeros((size, size))
    du = np.zeros((m, size))
    for j in range(size):
        h = 1e-6
        dz = np.zeros(size)
        dz[j] = h
        fp, up = tick(z0 + dz)
        fm, um = tick(z0 - dz)
        jac[:, j] = (fp - fm) / (2 * h)
        du[:, j] = (up - um) / (2 * h)
    ctrl.reset()
    minv = np.linalg.inv(np.asarray(rig.mass_matrix(q0), dtype=float) / inner.b)
    pivot = float(inner._pivot_ratio(inner.kdf, minv))
    eig = np.linalg.eigvals(jac).astype(complex)
    with np.errstate(divide="ignore"):
        s = np.log(eig) / period_s
    s = s[np.argsort(-s.real, kind="stable")]
    mag = np.abs(s)
    zeta = np.where(mag > 0, -s.real / np.where(mag > 0, mag, 1.0), -np.sign(s.real))
    axes = rig.axes
    states = [f"{ax.name}" for ax in axes] + [f"d{ax.name}" for ax in axes]
    unspec = [axes[i].name for i in rig.unspecified_indices]
    states += [f"{name}_d" for name in unspec] + [f"d{name}_d" for name in unspec]
    states += [f"{axes[i].name}_integral" for i in spec][:n_int]
    return LinearisedLoop(
        states=tuple(states),
        poles_per_s=s,
        damping=np.clip(zeta, -1.0, 1.0),
        gains=du[:, : 2 * n],
        gain_names=tuple(states[: 2 * n]),
        period_s=period_s,
        pivot_ratio=pivot,
        matrix=jac,
    )


def check_stable(rig: Any, dla: DlaParams, period_s: float, strict: bool = True) -> LinearisedLoop:
    """The linearisation, or a ConfigError naming the first unstable pole (``strict``: also when the
    law cannot be linearised at the operating point; otherwise that ControllerFault propagates)."""
    try:
        loop = linearise(rig, dla, period_s)
    except ControllerFault as err:
        if not strict:
            raise
        raise ConfigError(
            f"controller.dla: the law cannot be linearised at the operating point: {err}"
        ) from None
    # a pole on the axis (a rig's neutral mode: the ball-beam's, the wheel's heading) is not refused
    bad = [p for p in loop.poles_per_s if not p.real <= MARGINAL_PER_S]
    if bad:
        raise ConfigError(
            f"controller.dla: the linearised closed loop is unstable: eigenvalue {format_pole(bad[0])} 1/s "
            f"(Re > 0) with lambda = {list(dla.lambda_)}, kdf = {dla.kdf}, gamma = {dla.gamma:g}, "
            f"alpha1 = {dla.alpha1:g}, integral_gain_per_s = {dla.integral_gain_per_s:g} (docs/tuning.md)"
        )
    return loop


def format_pole(p: complex) -> str:
    if abs(p.imag) < 1e-9:
        return f"{p.real:.4g}"
    return f"{p.real:.4g} ± {abs(p.imag):.4g}j"


# --- the search ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SearchResult:
    start: LinearisedLoop
    best: LinearisedLoop
    constants: DlaParams
    evaluations: int
    feasible: bool
    searched: tuple[str, ...]


def _cholesky_lower(k: Sequence[Sequence[float]]) -> FloatArray:
    return np.asarray(np.linalg.cholesky(np.asarray(k, dtype=float)), dtype=np.float64)


def constants_from(vector: FloatArray, base: DlaParams, n: int, integral: bool = False) -> DlaParams:
    """The DlaParams a search vector stands for: (ln Λ (n), γ, α₁, the lower triangle of L[, k_I])."""
    lam = np.exp(vector[:n])
    gamma, alpha1 = float(vector[n]), float(vector[n + 1])
    n_l = n * (n + 1) // 2
    low = np.zeros((n, n))
    low[np.tril_indices(n)] = vector[n + 2 : n + 2 + n_l]
    kdf = low @ low.T
    kdf = 0.5 * (kdf + kdf.T)
    update: dict[str, Any] = {
        "lambda_": [float(v) for v in lam],
        "gamma": gamma,
        "alpha1": alpha1,
        "kdf": [[float(v) for v in row] for row in kdf],
    }
    if integral:
        update["integral_gain_per_s"] = float(vector[n + 2 + n_l])
    return base.model_copy(update=update)


def violation(loop: LinearisedLoop, cfg: TuneLinearConfig) -> float:
    """How far a loop is outside the constraints (0: inside): damping shortfall, relative gain excess
    and the pivot ratio's shortfall."""
    shortfall = np.clip(cfg.min_damping - loop.damping, 0.0, None).sum()
    shortfall += max(0.0, cfg.min_pivot_ratio - loop.pivot_ratio)
    bounds = np.asarray(cfg.max_gains, dtype=float)
    excess = np.clip(np.max(np.abs(loop.gains), axis=0) / bounds - 1.0, 0.0, None).sum()
    return float(shortfall + excess)


def _pair(lo_hi: Sequence[float]) -> tuple[float, float]:
    return float(lo_hi[0]), float(lo_hi[1])


def _within(value: float, lo_hi: Sequence[float]) -> float:
    return min(max(float(value), float(lo_hi[0])), float(lo_hi[1]))


def search(rig: Any, start: DlaParams, period_s: float, cfg: TuneLinearConfig) -> SearchResult:
    """Λ, K_Df, γ, α₁ (β unchanged) placing the slowest linearised pole furthest left within ``cfg``."""
    from scipy.optimize import differential_evolution

    n = rig.n
    cfg.check(2 * n)
    plant = discretised_plant(rig, period_s)
    start_loop = linearise(rig, start, period_s, plant)
    l0 = _cholesky_lower(start.kdf)[np.tril_indices(n)]
    f = cfg.kdf_factor
    chol_bounds = []
    diag = set(np.cumsum([0, *range(2, n + 1)]).tolist())  # positions of L's diagonal in tril order
    scale = float(np.max(np.abs(l0)))
    for k, v in enumerate(l0):
        if k in diag:
            chol_bounds.append((abs(v) / f, abs(v) * f))
        else:
            chol_bounds.append((-f * scale, f * scale))
    lo, hi = cfg.lambda_range_per_s
    bounds = [(math.log(lo), math.log(hi))] * n
    bounds += [_pair(cfg.gamma_range_per_s), _pair(cfg.alpha1_range), *chol_bounds]
    with_ki = bool(cfg.integral_range_per_s)
    if with_ki:
        bounds.append(_pair(cfg.integral_range_per_s))
    evaluations = 0

    def cost(vector: FloatArray) -> float:
        nonlocal evaluations
        evaluations += 1
        try:
            loop = linearise(rig, constants_from(vector, start, n, with_ki), period_s, plant)
        except (ControllerFault, ConfigError, np.linalg.LinAlgError, ValueError):
            return 1e6
        slowest = float(loop.poles_per_s[0].real)
        if not math.isfinite(slowest):
            return 1e6
        # feasible points rank by their slowest pole; infeasible ones sit above every feasible one
        v = violation(loop, cfg)
        return slowest if v == 0 else 1e3 * (1.0 + v) + slowest * 1e-3

    x0 = np.concatenate(
        [
            np.log(np.clip(start.lambda_, lo, hi)),
            [_within(start.gamma, cfg.gamma_range_per_s), _within(start.alpha1, cfg.alpha1_range)],
            [_within(v, b) for v, b in zip(l0, chol_bounds, strict=True)],
            [_within(start.integral_gain_per_s, cfg.integral_range_per_s)] if with_ki else [],
        ]
    )
    res = differential_evolution(
        cost,
        bounds,
        seed=cfg.seed,
        maxiter=cfg.iterations,
        popsize=cfg.population,
        x0=x0,
        polish=False,
        tol=1e-8,
        updating="immediate",
    )
    best = constants_from(np.asarray(res.x, dtype=float), start, n, with_ki)
    loop = linearise(rig, best, period_s)
    return SearchResult(
        start=start_loop,
        best=loop,
        constants=best,
        evaluations=evaluations,
        feasible=violation(loop, cfg) == 0 and loop.stable,
        searched=("lambda", "kdf", "gamma", "alpha1", *(("integral_gain_per_s",) if with_ki else ())),
    )
