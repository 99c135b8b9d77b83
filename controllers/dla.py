"""The DLA tracking law of thesis Chapter 2 for any n-DOF, m-input mechanical model.

The model is a rig (:class:`rigs.base.RigModel`: M, C, C_D, G, B = [b·I; 0], which axes a trajectory
specifies, how the others get their desired history, and the u₂ of the lower rows of (2.2)), or, for
the existing cart users, a :class:`controllers.model.MechanicalModel` with a :class:`Stabiliser`
(first m axes actuated *and* specified, :class:`CartStabiliser` is the cart's (5.32)). As in the
appendix code the law is formulated on (2.1) divided by b, so commands come out in input units.

The thesis's classes of specified coordinates (Chapter 2, "four subclasses") are index sets S
(specified) and U (unspecified): S on actuated axes (the cart), S on unactuated axes (the ball and
beam: the law generates the beam angle), S = all axes (the rolling wheel by inverse dynamics), or a
mix (the wheel's second scheme). The lower n − m rows L of (2.2) must vanish; they give U's desired
history in one of three ways (``desired_mode``):

- ``"acceleration"``: solved for q̈_d,U (needs M[L, U] invertible) and integrated twice;
- ``"velocity"``: solved for q̇_d,U with q̈_d,U the backward difference (q̇_d,U − q̇_d,U,prev)/T
  (Chapter 4's second scheme, for the wheel whose M[φ, θ] = 0), q_d,U integrated once;
- ``"none"``: every axis specified; u₂ alone makes the lower rows vanish.

Each :meth:`DlaLaw.step`:

1. P = K_D M⁻¹ (2.8);
2. the first matching equation (2.19) `P X + XᵀPᵀ = −β(K_D − K_Df)`, X = −C̄_D + [F_1m; 0], solved for
   F_1m and the unactuated block of C̄_D (the choice that reproduces the appendix, docs/thesis.md):
   n(n+1)/2 equations in m·n + (n−m)(n−m+1)/2 unknowns, exactly determined for m = 1 and solved in
   the minimum-norm sense for m ≥ 2 (the residual is reported);
3. K̇_D = P(C − C̄_D) + (C − C̄_D)ᵀPᵀ + β(K_D − K_Df) (2.20, with C'_D = −C̄_D);
4. F₂ = F_2m s with F_2m = −α₁P₁ᵀ (2.22)–(2.23); K_v = α₁P₁P₁ᵀ + sym(P(C_D + K̄_D)), K̄_D = γM (2.25);
5. G cancelled (2.28); u₂ from the rig; U's desired history from the lower rows of (2.2) = 0;
   u₁ = −(P₁ᵀP₁)⁻¹P₁ᵀ(s + P₂u₂) (2.35);
6. τ = [M q̈_r + C q̇_r + C_D q̇_r + G − K̄_D s]_upper + u₁ + F₁ + F₂ (upper rows of (2.2));
7. Lemma 2.1: c1 = λ_min(K_D), c2 = c4 = ‖K_D‖, c3 = λ_min(K_v), δ = ‖M⁻¹u‖, B (2.53);
8. (K_D, q_d,U, q̇_d,U) advanced by explicit Euler (the thesis) or RK4 with the plant state held.

K_D guard (``variant = "robust"``, a change against the thesis): ``kd_guard = "box"`` scales
K_D − K_Df back radially into ±``kd_box_ratio``·|K_Df| per entry with det K_D ≥ ``kd_min_det_ratio``
· det K_Df (the cart's choice, exactly :func:`controllers.dla.radial_kd_scale` for n = 2);
``kd_guard = "band"`` (what other rigs use: the wheel's kd33 moves 2 → 12) scales it back radially
only as far as needed to keep K_D positive definite with every eigenvalue in
[λ_min(K_Df)/``kd_band_ratio``, λ_max(K_Df)·``kd_band_ratio``]. ``variant = "thesis"`` runs (2.20)
as printed and faults when K_D leaves the box (±``kd_fault_ratio``) or the band.

The cart's loop uses the closed-form :class:`rigs.cart.dla.CartDla` (tested equal to this). A rig
with model kernels (``model_kernels()``, :mod:`controllers.model_kernels`) runs each tick as one
compiled call (:mod:`controllers.dla_kernel`, tested equal to the methods here); ``compiled=False``
keeps the readable path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from controllers.model import FloatArray, MechanicalModel
from labd.core.errors import ConfigError, ControllerFault

DesiredMode = Literal["acceleration", "velocity", "none"]


class Stabiliser(Protocol):
    """u₂ for the lower n − m rows of (2.2), in the model's force units (before the 1/b scaling)."""

    def u2(
        self, q: FloatArray, dq: FloatArray, q_d: FloatArray, dq_d: FloatArray, ddq_d_spec: FloatArray
    ) -> FloatArray: ...


class LawModel(Protocol):
    """What the law needs of a rig (:class:`rigs.base.RigModel` has all of it)."""

    @property
    def n(self) -> int: ...
    @property
    def m(self) -> int: ...
    @property
    def specified_indices(self) -> tuple[int, ...]: ...
    @property
    def unspecified_indices(self) -> tuple[int, ...]: ...
    @property
    def desired_mode(self) -> DesiredMode: ...
    @property
    def input_gain(self) -> float: ...

    def mass_matrix(self, q: FloatArray) -> FloatArray: ...
    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray: ...
    def damping_matrix(self) -> FloatArray: ...
    def gravity_vector(self, q: FloatArray) -> FloatArray: ...
    def input_matrix(self) -> FloatArray: ...
    def u2(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        lam: FloatArray,
        gamma: float,
    ) -> FloatArray: ...


class StabilisedModel:
    """A MechanicalModel with a Stabiliser seen as a rig: the first m axes actuated and specified."""

    desired_mode: DesiredMode = "acceleration"

    def __init__(self, model: MechanicalModel, stabiliser: Stabiliser) -> None:
        self.model, self.stabiliser = model, stabiliser
        self.n, self.m = model.n, model.m
        self.specified_indices = tuple(range(self.m))
        self.unspecified_indices = tuple(range(self.m, self.n))
        self.input_gain = float(np.asarray(model.input_matrix(), dtype=float)[0, 0])

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        return self.model.mass_matrix(q)

    def coriolis_matrix(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        return self.model.coriolis_matrix(q, dq)

    def damping_matrix(self) -> FloatArray:
        return self.model.damping_matrix()

    def gravity_vector(self, q: FloatArray) -> FloatArray:
        return self.model.gravity_vector(q)

    def input_matrix(self) -> FloatArray:
        return self.model.input_matrix()

    def u2(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        lam: FloatArray,
        gamma: float,
    ) -> FloatArray:
        return self.stabiliser.u2(q, dq, q_d, dq_d, ddq_d[: self.m])


@dataclass(frozen=True)
class DlaStep:
    """Everything one tick of the generic law computed (input units for u1, u2, f1, f2, command)."""

    command: FloatArray  # τ/b, m entries
    kd: FloatArray  # K_D used this tick
    kd_dot: FloatArray  # (2.20)
    q_d: FloatArray  # full desired coordinates used this tick
    dq_d: FloatArray
    ddq_d: FloatArray  # with the unspecified axes' accelerations from the lower rows of (2.2)
    s: FloatArray
    u1: FloatArray
    u2: FloatArray
    f1: FloatArray
    f2: FloatArray
    f1m: FloatArray
    cbar: FloatArray  # C̄_D (input units)
    kv: FloatArray
    c1: float
    c2: float
    c3: float
    delta: float
    bound: float
    pivot_ratio: float
    residual: float = 0.0  # ‖sym(P X) + β(K_D − K_Df)‖ of (2.19) after the (minimum-norm) solve


def _singular_values_2x2(a: FloatArray) -> tuple[float, float]:
    """(σ_min, σ_max) of a 2 × 2 matrix in closed form."""
    f2 = float(a[0, 0] ** 2 + a[0, 1] ** 2 + a[1, 0] ** 2 + a[1, 1] ** 2)
    det = abs(float(a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]))
    smax = math.sqrt(0.5 * (f2 + math.sqrt(max(f2 * f2 - 4.0 * det * det, 0.0))))
    return (det / smax if smax > 0 else 0.0), smax


class DlaLaw:
    """Generic DLA law with explicit, resettable state (K_D, q_d and q̇_d of the unspecified axes).

    ``DlaLaw(rig, kdf=…, …)`` for a rig model; a bare MechanicalModel whose first m axes are actuated
    and specified goes in as ``StabilisedModel(model, stabiliser)``.
    """

    def __init__(
        self,
        model: LawModel,
        *,
        kdf: Sequence[Sequence[float]] | FloatArray,
        lam: Sequence[float] | FloatArray,
        gamma: float,
        alpha1: float,
        beta: float,
        integrator: Literal["euler", "rk4"] = "euler",
        variant: Literal["robust", "thesis"] = "robust",
        kd_guard: Literal["box", "band"] | None = None,
        kd_box_ratio: float = 0.1,
        kd_min_det_ratio: float = 0.5,
        kd_fault_ratio: float = 1.0,
        kd_band_ratio: float = 10.0,
        singularity_margin: float = 0.05,
        bound_theta: float = 0.9993,
        initial_q_d: Sequence[float] | None = None,
        initial_dq_d: Sequence[float] | None = None,
        compiled: bool = True,
    ) -> None:
        if not hasattr(model, "specified_indices"):
            raise ConfigError(
                f"{type(model).__name__} says nothing about specified axes: pass a rig, or "
                "StabilisedModel(model, its u₂ stabiliser)"
            )
        rig = model
        n, m = rig.n, rig.m
        self.rig, self.n, self.m = rig, n, m
        self.model = model
        bmat = np.asarray(rig.input_matrix(), dtype=float)
        b = float(rig.input_gain)
        if (
            bmat.shape != (n, m)
            or not np.allclose(bmat[:m], b * np.eye(m))
            or np.any(bmat[m:] != 0)
            or not b > 0
        ):
            raise ConfigError("the DLA law needs an input matrix [b·I; 0] with b > 0")
        self.b = b
        self.kdf = np.asarray(kdf, dtype=float)
        if self.kdf.shape != (n, n) or not np.allclose(self.kdf, self.kdf.T):
            raise ConfigError(f"K_Df must be a symmetric {n}×{n} matrix")
        kdf_eig = np.linalg.eigvalsh(self.kdf)
        if kdf_eig[0] <= 0:
            raise ConfigError(f"K_Df {self.kdf.tolist()} is not positive definite")
        lam_v = np.asarray(lam, dtype=float)
        if lam_v.shape != (n,) or np.min(lam_v) <= 0:
            raise ConfigError(f"Λ {list(lam_v)} must be {n} positive numbers")
        self.lam_v = lam_v
        self.lam = np.diag(lam_v)
        if beta >= 0:
            raise ConfigError(f"β = {beta} must be < 0")
        self.gamma, self.alpha1, self.beta = gamma, alpha1, beta
        self.integrator, self.variant = integrator, variant
        self._rk4 = integrator == "rk4"
        self.kd_guard: Literal["box", "band"] = (
            kd_guard if kd_guard is not None else ("box" if isinstance(model, StabilisedModel) else "band")
        )
        self.kd_box_ratio, self.kd_min_det_ratio = kd_box_ratio, kd_min_det_ratio
        self.kd_fault_ratio, self.singularity_margin = kd_fault_ratio, singularity_margin
        if not kd_band_ratio > 1.0:
            raise ConfigError(f"kd_band_ratio = {kd_band_ratio} must be > 1")
        self.kd_band = (float(kdf_eig[0]) / kd_band_ratio, float(kdf_eig[-1]) * kd_band_ratio)
        self.bound_theta = bound_theta
        # the index sets: S (specified), U (unspecified), L (the lower, unactuated rows of (2.2))
        self.mode: DesiredMode = rig.desired_mode
        self.spec = np.asarray(rig.specified_indices, dtype=np.intp)
        self.unspec = np.asarray(rig.unspecified_indices, dtype=np.intp)
        self.lower = np.arange(m, n, dtype=np.intp)
        k_u = len(self.unspec)
        if sorted([*self.spec.tolist(), *self.unspec.tolist()]) != list(range(n)):
            raise ConfigError(
                f"specified axes {self.spec.tolist()} and unspecified {self.unspec.tolist()} "
                f"must split 0…{n - 1}"
            )
        if self.mode == "none" and k_u:
            raise ConfigError(
                f"desired_mode 'none' needs every axis specified; {self.unspec.tolist()} are not"
            )
        if self.mode != "none" and k_u != n - m:
            raise ConfigError(
                f"desired_mode {self.mode!r} solves the {n - m} lower rows of (2.2) for the unspecified "
                f"axes, so it needs {n - m} of them, not {k_u}"
            )
        self.initial_q_d = self._initial(initial_q_d, "initial_q_d", k_u)
        self.initial_dq_d = self._initial(initial_dq_d, "initial_dq_d", k_u)
        # (2.19) unknowns: F_1m (m × n) entries, then the upper triangle of C̄_D's unactuated block;
        # the equations are the upper triangle of the symmetric n × n matrix equation
        unknowns: list[tuple[str, int, int]] = [("f", a, j) for a in range(m) for j in range(n)]
        unknowns += [("c", i, j) for i in range(m, n) for j in range(i, n)]
        self._unknowns = unknowns
        self._eqs = [(i, j) for i in range(n) for j in range(i, n)]
        basis = np.zeros((len(unknowns), n, n))
        for col, (kind, i, j) in enumerate(unknowns):
            if kind == "f":
                basis[col, i, j] = 1.0
            else:
                basis[col, i, j] -= 1.0
                if i != j:
                    basis[col, j, i] -= 1.0
        self._eq_rows = np.array([i for i, _ in self._eqs], dtype=np.intp)
        self._eq_cols = np.array([j for _, j in self._eqs], dtype=np.intp)
        # sym(P X_k) is linear in P: the (2.19) matrix is one product with vec(P) per tick
        n_eq, n_unk = len(self._eqs), len(unknowns)
        lin = np.zeros((n_eq, n_unk, n * n))
        for col in range(n_unk):
            for k, unit in enumerate(np.eye(n * n)):
                pm = unit.reshape(n, n)
                sym = pm @ basis[col] + basis[col].T @ pm.T
                lin[:, col, k] = sym[self._eq_rows, self._eq_cols]
        self._lin = lin.reshape(n_eq * n_unk, n * n)
        self._shape_a = (n_eq, n_unk)
        self._n_f = m * n
        self._c_rows = np.array([i for kind, i, _ in unknowns if kind == "c"], dtype=np.intp)
        self._c_cols = np.array([j for kind, _, j in unknowns if kind == "c"], dtype=np.intp)
        self._exact = len(unknowns) == len(self._eqs)
        self.kernels = None
        if compiled and hasattr(rig, "model_kernels"):
            from controllers.model_kernels import kernels_for  # numba loads only where a rig has kernels

            self.kernels = kernels_for(rig)
        if self.kernels is not None:
            from controllers import dla_kernel
            from controllers.kernel_build import bind

            kk = self.kernels
            self._kernel = bind(
                dla_kernel, {"mass": kk.mass, "coriolis": kk.coriolis, "gravity": kk.gravity, "u2_fn": kk.u2}
            )
            ints = (
                self.spec, self.unspec, self.lower, self._c_rows, self._c_cols, self._eq_rows, self._eq_cols
            )  # fmt: skip
            self._args = (
                kk.params, np.ascontiguousarray(kk.damping, dtype=float), self.kdf, self.lam_v, self._lin,
                np.array([gamma, alpha1, beta, singularity_margin, bound_theta, kd_box_ratio,
                          kd_min_det_ratio, kd_fault_ratio, self.kd_band[0], self.kd_band[1]], dtype=float),
                np.array([m, dla_kernel.MODE_CODES[self.mode], n_eq, n_unk, int(self._exact), self._n_f,
                          int(variant == "robust"), int(self.kd_guard == "band"), int(integrator == "rk4")],
                         dtype=np.int64),
                *(np.ascontiguousarray(v, dtype=np.int64) for v in ints),
            )  # fmt: skip
            self._packed = dla_kernel.pack(self._args)  # the loop's tick: two arrays instead of fourteen
        self.reset()

    @property
    def compiled(self) -> bool:
        """Each tick is one compiled call (the rig has model kernels)."""
        return self.kernels is not None

    @staticmethod
    def _initial(values: Sequence[float] | None, what: str, k: int) -> FloatArray:
        if values is None:
            return np.zeros(k)
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.shape != (k,) or not np.all(np.isfinite(v)):
            raise ConfigError(f"{what} = {list(v)} must be {k} finite numbers (one per unspecified axis)")
        return v

    def reset(self) -> None:
        """K_D = K_Df and the unspecified axes' desired state at its initial value (t = 0)."""
        self.kd = self.kdf.copy()
        self.q_d_u = self.initial_q_d.copy()
        self.dq_d_u = self.initial_dq_d.copy()
        self._outputs: tuple[FloatArray, FloatArray, FloatArray] | None = None  # compiled_tick_values'

    # --- pieces -------------------------------------------------------------------------------------
    def _scaled(self, q: FloatArray, dq: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        b, rig = self.b, self.rig
        return (
            np.asarray(rig.mass_matrix(q), dtype=float) / b,
            np.asarray(rig.coriolis_matrix(q, dq), dtype=float) / b,
            np.asarray(rig.damping_matrix(), dtype=float) / b,
            np.asarray(rig.gravity_vector(q), dtype=float) / b,
        )

    def _first_matching(self, p: FloatArray, kd: FloatArray) -> tuple[FloatArray, FloatArray, float]:
        """(2.19) solved for F_1m and C̄_D (exactly for m = 1, minimum norm for m ≥ 2), and its residual."""
        n, m = self.n, self.m
        a = (self._lin @ p.ravel()).reshape(self._shape_a)  # column k: upper triangle of sym(P X_k)
        r = -self.beta * (kd - self.kdf)[self._eq_rows, self._eq_cols]
        # m = 1: square; m ≥ 2: minimum norm z = Aᵀ(AAᵀ)⁻¹r (full row rank away from the singularity)
        z = np.linalg.solve(a, r) if self._exact else a.T @ np.linalg.solve(a @ a.T, r)
        res = a @ z - r
        residual = math.sqrt(float(res @ res))
        f1m = z[: self._n_f].reshape(m, n)
        cbar = np.zeros((n, n))
        cvals = z[self._n_f :]
        cbar[self._c_rows, self._c_cols] = cvals
        cbar[self._c_cols, self._c_rows] = cvals
        return f1m, cbar, residual

    def _pivot_ratio(self, kd: FloatArray, minv: FloatArray) -> float:
        """σ_min(P₁₁)/σ_max(|K_D,1:| |M⁻¹_:1|): 0 at the (2.19) singularity, 1 without cancellation."""
        m = self.m
        if m == 1:
            num = abs(float(kd[0] @ minv[:, 0]))
            den = float(np.abs(kd[0]) @ np.abs(minv[:, 0]))
            return num / den if den > 0 else 0.0
        p11 = kd[:m, :] @ minv[:, :m]
        scale = np.abs(kd[:m, :]) @ np.abs(minv[:, :m])
        if m == 2:
            smax = _singular_values_2x2(scale)[1]
            smin = _singular_values_2x2(p11)[0]
        else:
            smax = float(np.linalg.svd(scale, compute_uv=False)[0])
            smin = float(np.linalg.svd(p11, compute_uv=False)[-1])
        return smin / smax if smax > 0 else 0.0

    def _evaluate(
        self,
        kd: FloatArray,
        q_d_u: FloatArray,
        dq_d_u: FloatArray,
        q: FloatArray,
        dq: FloatArray,
        spec: tuple[FloatArray, FloatArray, FloatArray],
        period_s: float,
    ) -> DlaStep:
        m = self.m
        S, U, L = self.spec, self.unspec, self.lower
        mm, cc, cd, gg = self._scaled(q, dq)
        minv: FloatArray = np.asarray(np.linalg.inv(mm), dtype=np.float64)
        ratio = self._pivot_ratio(kd, minv)
        if not ratio >= self.singularity_margin:
            raise ControllerFault(
                f"DLA near the (2.19) singularity: pivot ratio {ratio:.3g} < {self.singularity_margin:g} "
                f"at q = {q.tolist()}, K_D = {kd.tolist()}"
            )
        p = kd @ minv
        f1m, cbar, residual = self._first_matching(p, kd)
        cm = cc - cbar
        kd_dot = p @ cm + cm.T @ p.T + self.beta * (kd - self.kdf)
        lam = self.lam_v
        n = self.n
        q_d = np.empty(n)
        dq_d = np.empty(n)
        ddq_d = np.zeros(n)
        q_d[S], q_d[U] = spec[0], q_d_u
        dq_d[S], dq_d[U] = spec[1], dq_d_u
        ddq_d[S] = spec[2]
        e = q - q_d
        ccd = cc + cd
        if self.mode == "velocity":
            # u₂ with last tick's q̇_d,U; then the lower rows of (2.2) are linear in v = q̇_d,U:
            # q̇_r,U = v − Λe_U, s_U = q̇_U − v + Λe_U, q̈_d,U = (v − v_prev)/T (backward difference)
            u2 = np.asarray(self.rig.u2(q, dq, q_d, dq_d, ddq_d, lam, self.gamma), dtype=float) / self.b
            v_prev = dq_d_u
            dq_d[U] = 0.0
            ddq_d[U] = -v_prev / period_s
            de0 = dq - dq_d
            dq_r0 = dq_d - lam * e
            ddq_r0 = ddq_d - lam * de0
            s0 = dq - dq_r0
            rows0 = (mm[L] @ ddq_r0 + ccd[L] @ dq_r0 - self.gamma * (mm[L] @ s0) + gg[L]) + u2
            mlu = mm[np.ix_(L, U)]
            a_v = mlu * (1.0 / period_s + lam[U])[None, :] + ccd[np.ix_(L, U)] + self.gamma * mlu
            v = self._solve_lower(a_v, rows0, "q̇_d", q)
            dq_d[U] = v
            ddq_d[U] = (v - v_prev) / period_s
        else:
            u2 = np.asarray(self.rig.u2(q, dq, q_d, dq_d, ddq_d, lam, self.gamma), dtype=float) / self.b
        de = dq - dq_d
        s = de + lam * e
        dq_r = dq_d - lam * e
        if self.mode == "acceleration":
            # lower rows of (2.2) = 0 solved for q̈_d,U (q̈_d,U is still 0 in ddq_d)
            a0 = ddq_d - lam * de
            rest = mm[L] @ a0 + (ccd[L] @ dq_r - self.gamma * (mm[L] @ s) + gg[L]) + u2
            ddq_d[U] = self._solve_lower(mm[np.ix_(L, U)], rest, "q̈_d", q)
        ddq_r = ddq_d - lam * de
        p1, p2 = p[:, :m], p[:, m:]
        w = s + p2 @ u2
        if m == 1:
            col = p[:, 0]
            u1 = np.array([-float(col @ w) / float(col @ col)])
        else:
            u1 = -np.linalg.solve(p1.T @ p1, p1.T @ w)
        f1 = f1m @ s
        f2 = -self.alpha1 * (p1.T @ s)
        ms = mm @ s
        tau = (mm[:m] @ ddq_r + ccd[:m] @ dq_r + gg[:m] - self.gamma * ms[:m]) + u1 + f1 + f2
        pd = p @ (cd + self.gamma * mm)
        kv = self.alpha1 * (p1 @ p1.T) + 0.5 * (pd + pd.T)
        eig_kd = np.linalg.eigvalsh(kd)
        c1, c2 = float(eig_kd[0]), float(eig_kd[-1])
        c3 = float(np.linalg.eigvalsh(kv)[0])
        mu = minv @ np.concatenate([u1, u2])
        delta = math.sqrt(float(mu @ mu))
        bound = c2 / c3 * math.sqrt(c2 / c1) * delta / self.bound_theta if c3 > 0 and c1 > 0 else 0.0
        return DlaStep(
            tau,
            kd,
            kd_dot,
            q_d,
            dq_d,
            ddq_d,
            s,
            u1,
            u2,
            f1,
            f2,
            f1m,
            cbar,
            kv,
            c1,
            c2,
            c3,
            delta,
            bound,
            ratio,
            residual,
        )

    def _solve_lower(self, a: FloatArray, rhs: FloatArray, what: str, q: FloatArray) -> FloatArray:
        """−a⁻¹ rhs for the unspecified axes, or a fault where the lower rows lose them."""
        if a.shape == (1, 1):
            a00 = float(a[0, 0])
            if abs(a00) > 1e-12 * max(1.0, abs(float(rhs[0]))):
                return np.array([-float(rhs[0]) / a00])
            raise ControllerFault(
                f"DLA: the lower row of (2.2) does not determine {what} of the unspecified axis "
                f"(coefficient {a00:.3g}) at q = {q.tolist()}"
            )
        sv = np.linalg.svd(a, compute_uv=False)
        if not (sv[-1] > 1e-12 * max(1.0, float(np.max(np.abs(rhs)))) and math.isfinite(float(sv[0]))):
            raise ControllerFault(
                f"DLA: the lower rows of (2.2) do not determine {what} of the unspecified axes "
                f"(σ_min = {sv[-1]:.3g}) at q = {q.tolist()}"
            )
        return np.asarray(-np.linalg.solve(a, rhs), dtype=np.float64)

    def _rates(
        self,
        z: tuple[FloatArray, FloatArray, FloatArray],
        q: FloatArray,
        dq: FloatArray,
        spec: tuple[FloatArray, FloatArray, FloatArray],
        period_s: float = 1.0,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """d/dt of (K_D, q_d,U, q̇_d,U) at controller state z (velocity mode: q̇_d,U is not integrated)."""
        st = self._evaluate(z[0], z[1], z[2], q, dq, spec, period_s)
        u = self.unspec
        if self.mode == "velocity":
            return st.kd_dot, st.dq_d[u], np.zeros(len(u))
        return st.kd_dot, z[2], st.ddq_d[u]

    def _bound(self, kd_next: FloatArray) -> FloatArray:
        dev = kd_next - self.kdf
        if not np.all(np.isfinite(dev)):
            raise ControllerFault("DLA: K_D step is not finite")
        if self.variant == "robust":
            if self.kd_guard == "band":
                sigma = self._band_scale(dev)
            elif self.n == 2:
                kf = (self.kdf[0, 0], self.kdf[0, 1], self.kdf[1, 1])
                sigma = radial_kd_scale(
                    kf, (dev[0, 0], dev[0, 1], dev[1, 1]), self.kd_box_ratio, self.kd_min_det_ratio
                )
            else:
                sigma = self._generic_scale(dev)
            return kd_next if sigma >= 1.0 else self.kdf + sigma * dev
        if self.kd_guard == "band":
            if not self._in_band(kd_next):
                raise ControllerFault(
                    f"DLA: K_D left the eigenvalue band [{self.kd_band[0]:.4g}, {self.kd_band[1]:.4g}]: "
                    f"{kd_next.tolist()}"
                )
            return kd_next
        lim = self.kd_fault_ratio * np.maximum(np.abs(self.kdf), 1e-12)
        if np.any(np.abs(dev) > lim) or np.min(np.linalg.eigvalsh(kd_next)) <= 0:
            raise ControllerFault(f"DLA: K_D ran away from K_Df: {kd_next.tolist()}")
        return kd_next

    def _in_band(self, k: FloatArray) -> bool:
        eig = np.linalg.eigvalsh(k)
        return bool(eig[0] >= self.kd_band[0] and eig[-1] <= self.kd_band[1])

    def _band_scale(self, dev: FloatArray) -> float:
        """Largest σ ≤ 1 (bisection) with every eigenvalue of K_Df + σ·dev inside the band."""
        if self._in_band(self.kdf + dev):
            return 1.0
        lo, hi = 0.0, 1.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self._in_band(self.kdf + mid * dev) else (lo, mid)
        return lo

    def _generic_scale(self, dev: FloatArray) -> float:
        """n > 2: the box by ratios, then bisection for det(K_D) ≥ ratio·det(K_Df) and positive definite."""
        lim = self.kd_box_ratio * np.abs(self.kdf)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratios = np.where(np.abs(dev) > lim, lim / np.abs(dev), 1.0)
        sigma = float(min(1.0, np.min(ratios)))
        target = self.kd_min_det_ratio * float(np.linalg.det(self.kdf))

        def ok(sg: float) -> bool:
            k = self.kdf + sg * dev
            return float(np.linalg.det(k)) >= target and float(np.min(np.linalg.eigvalsh(k))) > 0

        if ok(sigma):
            return sigma
        lo, hi = 0.0, sigma
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        return lo

    # --- one tick -----------------------------------------------------------------------------------
    def compiled_tick(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        period_s: float,
    ) -> tuple[FloatArray, FloatArray, float]:
        """One compiled tick (float64 arrays in): (τ/b, the control record from the desired history to
        the Lemma 2.1 bound in controllers.base.ControlLayout order, the (2.19) residual); advances the
        law's state."""
        kd = self.kd
        status, info, command, block, kd_next, qdu, dqdu, residual = self._kernel.tick(
            *self._args, kd, self.q_d_u, self.dq_d_u, q, dq, q_d, dq_d, ddq_d, period_s, self.b
        )
        if status:
            self._raise(status, info, q, kd, command, kd_next)
        self.kd, self.q_d_u, self.dq_d_u = kd_next, qdu, dqdu
        return command, block, residual

    def compiled_tick_values(
        self,
        q: Sequence[float],
        dq: Sequence[float],
        q_d: Sequence[float],
        dq_d: Sequence[float],
        ddq_d: Sequence[float],
        period_s: float,
    ) -> tuple[FloatArray, FloatArray, float]:
        """:meth:`compiled_tick` from the loop's floats, the same kernel on the same values: the inputs
        packed into one array, the state advanced in place, and the command and record block returned
        in the law's own arrays (read them before the next tick: it overwrites them)."""
        x = np.array([*q, *dq, *q_d, *dq_d, *ddq_d], dtype=float)
        if self._outputs is None:
            n, m = self.n, self.m
            out = np.empty(m + 3 * n + n * (n + 1) // 2 + n + 3 * m + (n - m) + 6)  # command, block
            self._outputs = (out, out[:m], out[m:])
        out, command, block = self._outputs
        status, _, residual = self._kernel.tick_packed(
            *self._packed, self.kd, self.q_d_u, self.dq_d_u, x, period_s, self.b, out
        )
        if status:  # the state is as it was: the array tick fails the same way and says why
            n, k = self.n, len(self.spec)
            s = 2 * n
            self.compiled_tick(x[:n], x[n:s], x[s : s + k], x[s + k : s + 2 * k], x[s + 2 * k :], period_s)
            raise AssertionError("the compiled DLA tick failed on the packed values only")  # unreachable
        return command, block, residual

    def _compiled_step(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d: FloatArray,
        dq_d: FloatArray,
        ddq_d: FloatArray,
        period_s: float,
    ) -> DlaStep:
        """:meth:`step` by the compiled kernel, everything it computed."""
        kd = self.kd
        out, kd_next, qdu, dqdu = self._kernel.full(
            *self._args, kd, self.q_d_u, self.dq_d_u, q, dq, q_d, dq_d, ddq_d, period_s, self.b
        )
        if out[0]:
            self._raise(out[0], out[1], q, kd, out[2], kd_next)
        self.kd, self.q_d_u, self.dq_d_u = kd_next, qdu, dqdu
        return DlaStep(out[2], kd, *out[3:])

    def _raise(
        self,
        status: int,
        info: float,
        q: FloatArray,
        kd: FloatArray,
        command: FloatArray,
        kd_next: FloatArray,
    ) -> None:
        """The reference path's ControllerFault for a kernel's status code."""
        from controllers import dla_kernel

        if status == dla_kernel.FAULT_PIVOT:
            raise ControllerFault(
                f"DLA near the (2.19) singularity: pivot ratio {info:.3g} < {self.singularity_margin:g} "
                f"at q = {q.tolist()}, K_D = {kd.tolist()}"
            )
        if status == dla_kernel.FAULT_LOWER:
            what = "q̇_d" if self.mode == "velocity" else "q̈_d"
            if len(self.unspec) == 1:
                raise ControllerFault(
                    f"DLA: the lower row of (2.2) does not determine {what} of the unspecified axis "
                    f"(coefficient {info:.3g}) at q = {q.tolist()}"
                )
            raise ControllerFault(
                f"DLA: the lower rows of (2.2) do not determine {what} of the unspecified axes "
                f"(σ_min = {info:.3g}) at q = {q.tolist()}"
            )
        if status == dla_kernel.FAULT_NONFINITE_KD:
            raise ControllerFault("DLA: K_D step is not finite")
        if status == dla_kernel.FAULT_BAND:
            raise ControllerFault(
                f"DLA: K_D left the eigenvalue band [{self.kd_band[0]:.4g}, {self.kd_band[1]:.4g}]: "
                f"{kd_next.tolist()}"
            )
        if status == dla_kernel.FAULT_RUNAWAY:
            raise ControllerFault(f"DLA: K_D ran away from K_Df: {kd_next.tolist()}")
        raise ControllerFault(f"DLA produced a non-finite value (command {command.tolist()})")

    def step(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d_spec: FloatArray | Sequence[float],
        dq_d_spec: FloatArray | Sequence[float],
        ddq_d_spec: FloatArray | Sequence[float],
        period_s: float,
    ) -> DlaStep:
        """Evaluate the law at the current controller state, then advance that state by one tick.

        ``q``, ``dq``: n entries; the specified axes' (q_d, q̇_d, q̈_d): one entry per specified axis,
        in the rig's ``specified`` order; ``period_s``: the tick (s).
        """
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        spec = (
            np.atleast_1d(np.asarray(q_d_spec, float)),
            np.atleast_1d(np.asarray(dq_d_spec, float)),
            np.atleast_1d(np.asarray(ddq_d_spec, float)),
        )
        k = len(self.spec)
        if any(a.shape != (k,) for a in spec) or q.shape != (self.n,) or dq.shape != (self.n,):
            raise ConfigError(
                f"DLA step needs q, q̇ of {self.n} entries and q_d, q̇_d, q̈_d of {k} (the specified axes); "
                f"got {q.shape}, {dq.shape}, {[a.shape for a in spec]}"
            )
        T = period_s
        if self.kernels is not None:
            return self._compiled_step(q, dq, spec[0], spec[1], spec[2], T)
        out = self._evaluate(self.kd, self.q_d_u, self.dq_d_u, q, dq, spec, T)
        u = self.unspec
        velocity = self.mode == "velocity"
        k1 = (out.kd_dot, out.dq_d[u], np.zeros(len(u)) if velocity else out.ddq_d[u])
        z0 = (self.kd, self.q_d_u, self.dq_d_u)
        if self.integrator == "rk4":
            zs = [z0[i] + 0.5 * T * k1[i] for i in range(3)]
            k2 = self._rates((zs[0], zs[1], z0[2] if velocity else zs[2]), q, dq, spec, T)
            zs = [z0[i] + 0.5 * T * k2[i] for i in range(3)]
            k3 = self._rates((zs[0], zs[1], z0[2] if velocity else zs[2]), q, dq, spec, T)
            zs = [z0[i] + T * k3[i] for i in range(3)]
            k4 = self._rates((zs[0], zs[1], z0[2] if velocity else zs[2]), q, dq, spec, T)
            nxt = [z0[i] + T / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(3)]
        else:
            nxt = [z0[i] + T * k1[i] for i in range(3)]
        if velocity:
            nxt[2] = out.dq_d[u]  # kept for next tick's backward difference
        kd_next = self._bound(nxt[0])
        if not (
            np.all(np.isfinite(out.command))
            and np.all(np.isfinite(kd_next))
            and np.all(np.isfinite(nxt[1]))
            and np.all(np.isfinite(nxt[2]))
            and math.isfinite(out.bound)
        ):
            raise ControllerFault(f"DLA produced a non-finite value (command {out.command.tolist()})")
        self.kd, self.q_d_u, self.dq_d_u = kd_next, nxt[1], nxt[2]
        return out


def radial_kd_scale(
    kf: tuple[float, float, float], dev: tuple[float, float, float], box_ratio: float, min_det_ratio: float
) -> float:
    """σ ∈ [0, 1] with K_Df + σ·dev inside the ±box_ratio·|K_Df| box and det ≥ min_det_ratio·det K_Df."""
    sigma = 1.0
    for f, d in zip(kf, dev, strict=True):
        lim = box_ratio * abs(f)
        if abs(d) > lim:
            sigma = min(sigma, lim / abs(d))
    f1, f2, f3 = kf
    d1, d2, d3 = dev
    det_f = f1 * f3 - f2 * f2
    lin = f1 * d3 + f3 * d1 - 2.0 * f2 * d2
    quad = d1 * d3 - d2 * d2
    target = min_det_ratio * det_f
    if det_f + sigma * lin + sigma * sigma * quad >= target:
        return sigma
    # det(K_Df + σ dev) is quadratic in σ and above target at σ = 0: take its first crossing
    c0 = det_f - target
    if quad == 0.0:
        root = -c0 / lin
    else:
        disc = lin * lin - 4.0 * quad * c0
        sq = math.sqrt(max(disc, 0.0))
        roots = [r for r in ((-lin - sq) / (2.0 * quad), (-lin + sq) / (2.0 * quad)) if r > 0.0]
        root = min(roots) if roots else 0.0
    return max(0.0, min(sigma, root))
