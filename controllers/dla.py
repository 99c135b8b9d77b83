"""The DLA tracking law of thesis Chapter 2 for any n-DOF, m-input mechanical model.

The model is anything with the :class:`controllers.model.MechanicalModel` shape (M, C, C_D, G and an
input matrix B whose upper m×m block is b·I and whose lower rows are 0). As in the appendix code the
law is formulated on (2.1) divided by b, so commands come out in input units (volts, or newtons when
b = 1). The first m coordinates are actuated and specified by the trajectory; the last n − m are the
unspecified ones whose reference acceleration comes from the lower rows of (2.2), stabilised by a
per-system u₂ (:class:`CartStabiliser` is the cart's (5.32)).

Each :meth:`DlaLaw.step`:

1. P = K_D M⁻¹ (2.8);
2. the first matching equation (2.19) `P X + XᵀPᵀ = −β(K_D − K_Df)`, X = −C̄_D + [F_1m; 0], solved for
   all of F_1m and the unactuated block of C̄_D (the choice that reproduces the appendix, docs/thesis.md);
3. K̇_D = P(C − C̄_D) + (C − C̄_D)ᵀPᵀ + β(K_D − K_Df) (2.20, with C'_D = −C̄_D);
4. F₂ = F_2m s with F_2m = −α₁P₁ᵀ (2.22)–(2.23); K_v = α₁P₁P₁ᵀ + sym(P(C_D + K̄_D)), K̄_D = γM (2.25);
5. G cancelled (2.28); u₂ from the stabiliser; q̈_d of the unspecified coordinates from the lower rows
   of (2.2) = 0; u₁ = −(P₁ᵀP₁)⁻¹P₁ᵀ(s + P₂u₂) (2.35);
6. τ = [M q̈_r + C q̇_r + C_D q̇_r + G − K̄_D s]_upper + u₁ + F₁ + F₂ (upper rows of (2.2));
7. Lemma 2.1: c1 = λ_min(K_D), c2 = c4 = ‖K_D‖, c3 = λ_min(K_v), δ = ‖M⁻¹u‖, B (2.53);
8. (K_D, q_d,u, q̇_d,u) advanced by explicit Euler (the thesis) or RK4 with the state held.

The robust variant (default in labd, see :mod:`controllers.dla_cart`) bounds K_D − K_Df radially.
This module is the reference; the loop uses the closed-form :class:`controllers.dla_cart.CartDla`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from controllers.dla_cart import radial_kd_scale
from controllers.model import CartPendulumParams, FloatArray, MechanicalModel
from labd.config.control import DlaParams
from labd.errors import ConfigError, ControllerFault


class Stabiliser(Protocol):
    """u₂ for the lower n − m rows of (2.2), in the model's force units (before the 1/b scaling)."""

    def u2(
        self, q: FloatArray, dq: FloatArray, q_d: FloatArray, dq_d: FloatArray, ddq_d_spec: FloatArray
    ) -> FloatArray: ...


class CartStabiliser:
    """(5.32): u₂ = ½m_p l cosθ(ẍ_d − λ₁ė₁) + ½m_p g l sinθ − ½γ m_p l cosθ s₁ + J(γ ė₂ + λ₂θ̇)."""

    def __init__(self, params: CartPendulumParams, lam: Sequence[float], gamma: float) -> None:
        self.p = params
        self.l1, self.l2 = float(lam[0]), float(lam[1])
        self.gamma = gamma

    def u2(
        self, q: FloatArray, dq: FloatArray, q_d: FloatArray, dq_d: FloatArray, ddq_d_spec: FloatArray
    ) -> FloatArray:
        p, l1, l2, g = self.p, self.l1, self.l2, self.gamma
        c, sn = math.cos(q[1]), math.sin(q[1])
        de1 = dq[0] - dq_d[0]
        s1 = de1 + l1 * (q[0] - q_d[0])
        val = (
            p.half_ml * c * (ddq_d_spec[0] - l1 * de1)
            + p.half_ml * p.gravity_mps2 * sn
            - g * p.half_ml * c * s1
            + p.pendulum_inertia_kgm2 * (g * (dq[1] - dq_d[1]) + l2 * dq[1])
        )
        return np.array([val])


@dataclass(frozen=True)
class DlaStep:
    """Everything one tick of the generic law computed (input units for u1, u2, f1, f2, command)."""

    command: FloatArray  # τ/b, m entries
    kd: FloatArray  # K_D used this tick
    kd_dot: FloatArray  # (2.20)
    q_d: FloatArray  # full desired coordinates used this tick
    dq_d: FloatArray
    ddq_d: FloatArray  # with the unspecified accelerations from the lower rows of (2.2)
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


class DlaLaw:
    """Generic DLA law with explicit, resettable state (K_D, q_d and q̇_d of the unspecified coordinates)."""

    def __init__(
        self,
        model: MechanicalModel,
        stabiliser: Stabiliser,
        *,
        kdf: Sequence[Sequence[float]],
        lam: Sequence[float],
        gamma: float,
        alpha1: float,
        beta: float,
        integrator: Literal["euler", "rk4"] = "euler",
        variant: Literal["robust", "thesis"] = "robust",
        kd_box_ratio: float = 0.1,
        kd_min_det_ratio: float = 0.5,
        kd_fault_ratio: float = 1.0,
        singularity_margin: float = 0.05,
        bound_theta: float = 0.9993,
    ) -> None:
        n, m = model.n, model.m
        self.model, self.stabiliser, self.n, self.m = model, stabiliser, n, m
        bmat = np.asarray(model.input_matrix(), dtype=float)
        b = float(bmat[0, 0])
        if (
            bmat.shape != (n, m)
            or not np.allclose(bmat[:m], b * np.eye(m))
            or np.any(bmat[m:] != 0)
            or b <= 0
        ):
            raise ConfigError("the DLA law needs an input matrix [b·I; 0] with b > 0")
        self.b = b
        self.kdf = np.asarray(kdf, dtype=float)
        if self.kdf.shape != (n, n) or not np.allclose(self.kdf, self.kdf.T):
            raise ConfigError(f"K_Df must be a symmetric {n}×{n} matrix")
        if np.min(np.linalg.eigvalsh(self.kdf)) <= 0:
            raise ConfigError(f"K_Df {self.kdf.tolist()} is not positive definite")
        self.lam = np.diag(np.asarray(lam, dtype=float))
        if self.lam.shape != (n, n) or np.min(np.diag(self.lam)) <= 0:
            raise ConfigError(f"Λ {list(lam)} must be {n} positive numbers")
        if beta >= 0:
            raise ConfigError(f"β = {beta} must be < 0")
        self.gamma, self.alpha1, self.beta = gamma, alpha1, beta
        self.integrator, self.variant = integrator, variant
        self.kd_box_ratio, self.kd_min_det_ratio = kd_box_ratio, kd_min_det_ratio
        self.kd_fault_ratio, self.singularity_margin = kd_fault_ratio, singularity_margin
        self.bound_theta = bound_theta
        # unknowns of (2.19): F_1m (m × n) entries, then the upper triangle of C̄_D's unactuated block
        self._unknowns: list[tuple[str, int, int]] = [("f", a, j) for a in range(m) for j in range(n)]
        self._unknowns += [("c", i, j) for i in range(m, n) for j in range(i, n)]
        self._eqs = [(i, j) for i in range(n) for j in range(i, n)]
        if len(self._unknowns) != len(self._eqs):
            raise ConfigError(
                f"(2.19) with this C̄_D choice has {len(self._unknowns)} unknowns for {len(self._eqs)} "
                f"equations (n = {n}, m = {m}); it is exactly determined only when m·n + (n−m)(n−m+1)/2 "
                "= n(n+1)/2"
            )
        self.reset()

    def reset(self) -> None:
        self.kd = self.kdf.copy()
        self.q_d_u = np.zeros(self.n - self.m)
        self.dq_d_u = np.zeros(self.n - self.m)

    # --- pieces -------------------------------------------------------------------------------------
    def _scaled(self, q: FloatArray, dq: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        b = self.b
        md = self.model
        return (
            md.mass_matrix(q) / b,
            md.coriolis_matrix(q, dq) / b,
            md.damping_matrix() / b,
            md.gravity_vector(q) / b,
        )

    def _first_matching(self, p: FloatArray, kd: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(2.19) solved for F_1m and C̄_D."""
        n, m = self.n, self.m
        rhs = -self.beta * (kd - self.kdf)
        a = np.empty((len(self._eqs), len(self._unknowns)))
        for col, (kind, i, j) in enumerate(self._unknowns):
            x = np.zeros((n, n))
            if kind == "f":
                x[i, j] = 1.0
            else:
                x[i, j] -= 1.0
                if i != j:
                    x[j, i] -= 1.0
            sym = p @ x + x.T @ p.T
            a[:, col] = [sym[r, c] for r, c in self._eqs]
        r = np.array([rhs[i, j] for i, j in self._eqs])
        z = np.linalg.solve(a, r)
        f1m = z[: m * n].reshape(m, n)
        cbar = np.zeros((n, n))
        for (kind, i, j), val in zip(self._unknowns, z, strict=True):
            if kind == "c":
                cbar[i, j] = cbar[j, i] = val
        return f1m, cbar

    def _pivot_ratio(self, kd: FloatArray, minv: FloatArray) -> float:
        """σ_min(P₁₁)/σ_max(|K_D,1:| |M⁻¹_:1|): 0 at the (2.19) singularity, 1 without cancellation."""
        m = self.m
        p11 = kd[:m, :] @ minv[:, :m]
        scale = np.abs(kd[:m, :]) @ np.abs(minv[:, :m])
        smax = float(np.linalg.norm(scale, 2))
        return float(np.linalg.svd(p11, compute_uv=False)[-1]) / smax if smax > 0 else 0.0

    def _evaluate(
        self,
        kd: FloatArray,
        q_d_u: FloatArray,
        dq_d_u: FloatArray,
        q: FloatArray,
        dq: FloatArray,
        spec: tuple[FloatArray, FloatArray, FloatArray],
    ) -> DlaStep:
        n, m = self.n, self.m
        mm, cc, cd, gg = self._scaled(q, dq)
        minv: FloatArray = np.asarray(np.linalg.inv(mm), dtype=np.float64)
        ratio = self._pivot_ratio(kd, minv)
        if not ratio >= self.singularity_margin:
            raise ControllerFault(
                f"DLA near the (2.19) singularity: pivot ratio {ratio:.3g} < {self.singularity_margin:g} "
                f"at q = {q.tolist()}, K_D = {kd.tolist()}"
            )
        p = kd @ minv
        f1m, cbar = self._first_matching(p, kd)
        cm = cc - cbar
        kd_dot = p @ cm + cm.T @ p.T + self.beta * (kd - self.kdf)
        q_d = np.concatenate([spec[0], q_d_u])
        dq_d = np.concatenate([spec[1], dq_d_u])
        e, de = q - q_d, dq - dq_d
        s = de + self.lam @ e
        dq_r = dq_d - self.lam @ e
        u2 = np.asarray(self.stabiliser.u2(q, dq, q_d, dq_d, spec[2]), dtype=float) / self.b
        # lower rows of (2.2) = 0 solved for the unspecified reference acceleration
        a0 = np.concatenate([spec[2], np.zeros(n - m)]) - self.lam @ de
        rest = ((cc + cd) @ dq_r - self.gamma * (mm @ s) + gg)[m:] + u2
        ddq_u = -np.linalg.solve(mm[m:, m:], mm[m:, :] @ a0 + rest)
        ddq_d = np.concatenate([spec[2], ddq_u])
        ddq_r = ddq_d - self.lam @ de
        p1, p2 = p[:, :m], p[:, m:]
        u1 = -np.linalg.solve(p1.T @ p1, p1.T @ (s + p2 @ u2))
        f1 = f1m @ s
        f2 = -self.alpha1 * (p1.T @ s)
        tau = (mm @ ddq_r + (cc + cd) @ dq_r + gg - self.gamma * (mm @ s))[:m] + u1 + f1 + f2
        kv = self.alpha1 * (p1 @ p1.T) + 0.5 * (p @ (cd + self.gamma * mm) + (p @ (cd + self.gamma * mm)).T)
        eig_kd = np.linalg.eigvalsh(kd)
        c1, c2 = float(eig_kd[0]), float(eig_kd[-1])
        c3 = float(np.linalg.eigvalsh(kv)[0])
        delta = float(np.linalg.norm(minv @ np.concatenate([u1, u2])))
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
        )

    def _rates(
        self,
        z: tuple[FloatArray, FloatArray, FloatArray],
        q: FloatArray,
        dq: FloatArray,
        spec: tuple[FloatArray, FloatArray, FloatArray],
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        st = self._evaluate(z[0], z[1], z[2], q, dq, spec)
        return st.kd_dot, z[2], st.ddq_d[self.m :]

    def _bound(self, kd_next: FloatArray) -> FloatArray:
        dev = kd_next - self.kdf
        if self.variant == "robust":
            if not np.all(np.isfinite(dev)):
                raise ControllerFault("DLA: K_D step is not finite")
            if self.n == 2:
                kf = (self.kdf[0, 0], self.kdf[0, 1], self.kdf[1, 1])
                sigma = radial_kd_scale(
                    kf, (dev[0, 0], dev[0, 1], dev[1, 1]), self.kd_box_ratio, self.kd_min_det_ratio
                )
            else:
                sigma = self._generic_scale(dev)
            return kd_next if sigma >= 1.0 else self.kdf + sigma * dev
        lim = self.kd_fault_ratio * np.maximum(np.abs(self.kdf), 1e-12)
        if np.any(np.abs(dev) > lim) or np.min(np.linalg.eigvalsh(kd_next)) <= 0:
            raise ControllerFault(f"DLA: K_D ran away from K_Df: {kd_next.tolist()}")
        return kd_next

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
    def step(
        self,
        q: FloatArray,
        dq: FloatArray,
        q_d_spec: FloatArray,
        dq_d_spec: FloatArray,
        ddq_d_spec: FloatArray,
        period_s: float,
    ) -> DlaStep:
        """Evaluate the law at the current controller state, then advance that state by one tick."""
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        spec = (
            np.atleast_1d(np.asarray(q_d_spec, float)),
            np.atleast_1d(np.asarray(dq_d_spec, float)),
            np.atleast_1d(np.asarray(ddq_d_spec, float)),
        )
        out = self._evaluate(self.kd, self.q_d_u, self.dq_d_u, q, dq, spec)
        T = period_s
        z0 = (self.kd, self.q_d_u, self.dq_d_u)
        if self.integrator == "rk4":
            k1 = (out.kd_dot, self.dq_d_u, out.ddq_d[self.m :])
            zs = [z0[i] + 0.5 * T * k1[i] for i in range(3)]
            k2 = self._rates((zs[0], zs[1], zs[2]), q, dq, spec)
            zs = [z0[i] + 0.5 * T * k2[i] for i in range(3)]
            k3 = self._rates((zs[0], zs[1], zs[2]), q, dq, spec)
            zs = [z0[i] + T * k3[i] for i in range(3)]
            k4 = self._rates((zs[0], zs[1], zs[2]), q, dq, spec)
            nxt = [z0[i] + T / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(3)]
        else:
            nxt = [
                self.kd + T * out.kd_dot,
                self.q_d_u + T * self.dq_d_u,
                self.dq_d_u + T * out.ddq_d[self.m :],
            ]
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


def cart_law_from_config(
    plant: CartPendulumParams, dla: DlaParams, coriolis: Literal["physical", "appendix"] | None = None
) -> DlaLaw:
    """The generic law on the cart model (5.26) with the cart stabiliser (5.32) and ``dla``'s constants."""
    from controllers.model import CartPendulumModel

    model = CartPendulumModel(plant, coriolis if coriolis is not None else dla.coriolis)
    return DlaLaw(
        model,
        CartStabiliser(plant, dla.lambda_, dla.gamma),
        kdf=dla.kdf,
        lam=dla.lambda_,
        gamma=dla.gamma,
        alpha1=dla.alpha1,
        beta=dla.beta,
        integrator=dla.integrator,
        variant=dla.variant,
        kd_box_ratio=dla.kd_box_ratio,
        kd_min_det_ratio=dla.kd_min_det_ratio,
        kd_fault_ratio=dla.kd_fault_ratio,
        singularity_margin=dla.singularity_margin,
        bound_theta=dla.bound_theta,
    )
