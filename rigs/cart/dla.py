"""The DLA tracking law specialised to the cart (n = 2, m = 1): plain floats, no per-tick allocation.

Each tick is one compiled call (:func:`rigs.cart.kernels.dla_tick`, the same arithmetic as the readable
tick here, held to it bit for bit) up to the Lemma 2.1 quantities, which stay Python's ``hypot``.

Same law as :mod:`controllers.dla` (the generic n-DOF one; tests hold the two to 1e-9), written out
in closed form. The law is formulated, as in the appendix code, on model (2.1) divided by the input
gain b (A4 for a DAQ-volt input, 1 for the Chapter 3 force input), so the command comes out in input
units and F₂ = −α₁P₁ᵀs is taken with P = K_D(M/b)⁻¹. Per tick, with e = q − q_d:

1. P = K_D M⁻¹ (2.8); the first matching equation (2.19) solved for F_1m = (f_a, f_b) and the
   unactuated entry c̄ of C̄_D (the appendix's choice, docs/thesis.md);
2. K̇_D from (2.20) with C'_D = −C̄_D; F₂ from (2.22)–(2.23); G cancelled (2.28);
3. u₂ from (5.32), θ̈_d from the lower row of (2.2), u₁ from (2.35);
4. τ from the upper row of (2.2); Lemma 2.1 quantities c1, c2 = c4, c3, δ, B (2.53);
5. (K_D, θ_d, θ̇_d) advanced by one explicit Euler step (the thesis) or RK4 with the state held.

**Robust variant (labd's default, a change against the thesis).** (2.20) linearised at K_Df has a
neutral direction; friction and observer error push K_D along it until it blows up (docs/thesis.md). After
each step the deviation K_D − K_Df is scaled back radially into a box of ±``kd_box_ratio``·|K_Df| per
entry (ratios between entries kept) and further, if needed, so that det K_D ≥ ``kd_min_det_ratio`` ·
det K_Df. ``variant = "thesis"`` runs (2.20) as printed and faults when K_D leaves
±``kd_fault_ratio``·|K_Df| or stops being positive definite.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from controllers.base import (
    DLA_RECORD,
    I_BOUND,
    I_C1,
    I_C2,
    I_C3,
    I_DDTHETA_D,
    I_DELTA,
    I_DTHETA_D,
    I_F1,
    I_F2,
    I_KD11,
    I_KD12,
    I_KD22,
    I_S1,
    I_S2,
    I_S_NORM,
    I_THETA_D,
    I_U1,
    I_U2,
    CartController,
)
from controllers.config import DlaParams
from controllers.dla import DlaLaw, StabilisedModel, radial_kd_scale
from controllers.model import FloatArray
from labd.core.errors import ControllerFault
from rigs.cart.model import CartPendulumModel, CartPendulumParams


def sym2_eig(a: float, b: float, d: float) -> tuple[float, float]:
    """(λ_min, λ_max) of the symmetric 2×2 matrix [[a, b], [b, d]]."""
    mean = 0.5 * (a + d)
    r = math.hypot(0.5 * (a - d), b)
    return mean - r, mean + r


#: the methods the compiled tick stands for: a subclass that overrides one runs the readable tick
_KERNEL_METHODS = ("_rates", "_rk4_step", "_bound_kd", "_reference_command")


class CartDla(CartController):
    """Fast DLA law for the cart (the one the loop uses)."""

    name = "dla"
    record = DLA_RECORD

    def __init__(
        self,
        plant: CartPendulumParams,
        dla: DlaParams,
        input_gain: float | None = None,
        compiled: bool = True,
    ) -> None:
        b = plant.a4_n_per_v if input_gain is None else input_gain
        self.plant = plant
        self.params = dla
        self._b = b
        self._m11 = plant.cart_mass_kg / b
        self._hml = plant.half_ml / b
        self._m22 = plant.pendulum_inertia_kgm2 / b
        self._a3 = plant.a3_ns_per_m / b
        self._g = plant.gravity_mps2
        self._j_phys = plant.pendulum_inertia_kgm2
        self._hml_phys = plant.half_ml
        self._c22_coef = (
            plant.pendulum_mass_kg * plant.pendulum_length_m**2 / 3.0 / b
            if dla.coriolis == "appendix"
            else 0.0
        )
        kf = dla.kdf
        self._kf = (float(kf[0][0]), float(kf[0][1]), float(kf[1][1]))
        self._l1, self._l2 = float(dla.lambda_[0]), float(dla.lambda_[1])
        self._gamma, self._alpha1, self._beta = dla.gamma, dla.alpha1, dla.beta
        self._rk4 = dla.integrator == "rk4"
        self._robust = dla.variant == "robust"
        self._margin = dla.singularity_margin
        self._inv_theta = 1.0 / dla.bound_theta
        self._kernel: Any = None
        cls = type(self)
        if compiled and all(getattr(cls, f) is getattr(CartDla, f) for f in _KERNEL_METHODS):
            from rigs.cart import kernels  # numba loads only where a cart's law runs

            self._kernel = kernels.dla_tick
            self._lp = np.array(
                [self._hml, self._m11, self._m22, self._margin, *self._kf, self._beta, self._c22_coef,
                 self._l1, self._l2, self._gamma, self._hml_phys, self._g, self._j_phys, self._b,
                 self._alpha1, self._a3, float(self._rk4), float(self._robust), dla.kd_box_ratio,
                 dla.kd_min_det_ratio, dla.kd_fault_ratio],
                dtype=float,
            )  # fmt: skip
            assert self._lp.shape == (kernels.N_LAW,)
            self._out = np.zeros(kernels.N_OUT)
            # loaded from numba's cache now, while the law is built, not on a run's first tick: a
            # DAQ-paced run's samples would queue behind a load of a few hundred milliseconds
            self._kernel(np.array([*self._kf, *[0.0] * 9, 1e-3]), self._lp, self._out)  # at rest
        self.reset()

    @property
    def compiled(self) -> bool:
        """Whether a tick is one compiled call (rigs.cart.kernels.dla_tick): unless ``compiled=False`` or a
        subclass changes the law's arithmetic."""
        return self._kernel is not None

    def reset(self) -> None:
        self.kd11, self.kd12, self.kd22 = self._kf
        self.theta_d_rad = 0.0
        self.dtheta_d_radps = 0.0

    # --- the law ------------------------------------------------------------------------------------
    def _rates(
        self,
        k1: float,
        k2: float,
        k3: float,
        thd: float,
        dthd: float,
        th: float,
        dth: float,
        e1: float,
        de1: float,
        ddxd: float,
        dxd: float,
        c: float,
        sn: float,
    ) -> tuple[float, ...]:
        """Everything of one evaluation; the first five entries are d/dt of (k1, k2, k3, θ_d, θ̇_d)."""
        b_hml = self._hml
        m11, m22 = self._m11, self._m22
        m12 = -b_hml * c
        detm = m11 * m22 - m12 * m12
        i11, i12, i22 = m22 / detm, -m12 / detm, m11 / detm
        # P = K_D M⁻¹ (2.8)
        p11 = k1 * i11 + k2 * i12
        p12 = k1 * i12 + k2 * i22
        p21 = k2 * i11 + k3 * i12
        p22 = k2 * i12 + k3 * i22
        num = k1 * m22 - k2 * m12
        den = abs(k1 * m22) + abs(k2 * m12)
        if not den > 0.0 or abs(num) < self._margin * den:
            raise ControllerFault(
                f"DLA near the (2.19) singularity 2·kd11·l + 3·kd12·cosθ = 0: θ = {th:.4g} rad, "
                f"K_D = [[{k1:.4g}, {k2:.4g}], [{k2:.4g}, {k3:.4g}]] (pivot ratio {abs(num) / den:.3g})"
                if den > 0.0
                else f"DLA: K_D row 1 vanished (kd11 = {k1:.4g}, kd12 = {k2:.4g})"
            )
        kf1, kf2, kf3 = self._kf
        beta = self._beta
        r11, r12, r22 = -beta * (k1 - kf1), -beta * (k2 - kf2), -beta * (k3 - kf3)
        # (2.19): sym(P X) = −β(K_D − K_Df), X = [[f_a, f_b], [0, −c̄]]
        fa = r11 / (2.0 * p11)
        detp = p11 * p22 - p12 * p21
        rhs1 = r12 - p21 * fa
        rhs2 = 0.5 * r22
        fb = (p22 * rhs1 - p12 * rhs2) / detp
        cbar = (p21 * rhs1 - p11 * rhs2) / detp
        # (2.20) with C'_D = −C̄_D
        c12 = b_hml * sn * dth
        c22 = self._c22_coef * dth
        dk1 = -r11
        dk2 = p11 * c12 + p12 * (c22 - cbar) - r12
        dk3 = 2.0 * (p21 * c12 + p22 * (c22 - cbar)) - r22
        # errors and the sliding vector (2.3)–(2.4)
        l1, l2, gamma = self._l1, self._l2, self._gamma
        e2 = th - thd
        de2 = dth - dthd
        s1 = de1 + l1 * e1
        s2 = de2 + l2 * e2
        qr1d = dxd - l1 * e1
        qr2d = dthd - l2 * e2
        acc1 = ddxd - l1 * de1
        # u2 (5.32) in input units
        u2 = (
            self._hml_phys * c * acc1
            + self._hml_phys * self._g * sn
            - gamma * self._hml_phys * c * s1
            + self._j_phys * (gamma * de2 + l2 * dth)
        ) / self._b
        # lower row of (2.2) = 0 solved for θ̈_d
        g2 = -b_hml * self._g * sn
        thdd = l2 * de2 - (m12 * acc1 + c22 * qr2d - gamma * (m12 * s1 + m22 * s2) + g2 + u2) / m22
        return (
            dk1,
            dk2,
            dk3,
            dthd,
            thdd,
            p11,
            p12,
            p21,
            p22,
            fa,
            fb,
            s1,
            s2,
            qr1d,
            qr2d,
            acc1,
            u2,
            m12,
            i11,
            i12,
            i22,
            c12,
            de2,
            e2,
        )

    def command(
        self,
        cart_position_m: float,
        pendulum_angle_rad: float,
        cart_velocity_mps: float,
        pendulum_rate_radps: float,
        x_d_m: float,
        dx_d_mps: float,
        ddx_d_mps2: float,
        period_s: float,
        record: list[float],
    ) -> float:
        kernel = self._kernel
        if kernel is None:
            return self._reference_command(
                cart_position_m, pendulum_angle_rad, cart_velocity_mps, pendulum_rate_radps, x_d_m, dx_d_mps,
                ddx_d_mps2, period_s, record,
            )  # fmt: skip
        k1, k2, k3 = self.kd11, self.kd12, self.kd22
        thd, dthd = self.theta_d_rad, self.dtheta_d_radps
        z = np.array([k1, k2, k3, thd, dthd, cart_position_m, pendulum_angle_rad, cart_velocity_mps,
                      pendulum_rate_radps, x_d_m, dx_d_mps, ddx_d_mps2, period_s])  # fmt: skip
        out = self._out
        if kernel(z, self._lp, out):  # a fault: the reference raises it, with its message
            self._reference_command(
                cart_position_m, pendulum_angle_rad, cart_velocity_mps, pendulum_rate_radps, x_d_m, dx_d_mps,
                ddx_d_mps2, period_s, record,
            )  # fmt: skip
            raise AssertionError("the compiled cart DLA faulted where the reference did not")  # unreachable
        volts, n1, n2, n3, n4, n5, thdd, s1, s2, u1, u2, f1, f2, p11, p21, i11, i12, i22 = out.tolist()
        return self._finish(k1, k2, k3, thd, dthd, thdd, p11, p21, i11, i12, i22, s1, s2, u1, u2, f1, f2,
                            volts, n1, n2, n3, n4, n5, record)  # fmt: skip

    def _reference_command(
        self,
        cart_position_m: float,
        pendulum_angle_rad: float,
        cart_velocity_mps: float,
        pendulum_rate_radps: float,
        x_d_m: float,
        dx_d_mps: float,
        ddx_d_mps2: float,
        period_s: float,
        record: list[float],
    ) -> float:
        """The readable tick, in plain floats (the compiled one, :mod:`rigs.cart.kernels`, is tested equal
        to it bit for bit)."""
        k1, k2, k3 = self.kd11, self.kd12, self.kd22
        thd, dthd = self.theta_d_rad, self.dtheta_d_radps
        th, dth = pendulum_angle_rad, pendulum_rate_radps
        e1 = cart_position_m - x_d_m
        de1 = cart_velocity_mps - dx_d_mps
        c, sn = math.cos(th), math.sin(th)
        r = self._rates(k1, k2, k3, thd, dthd, th, dth, e1, de1, ddx_d_mps2, dx_d_mps, c, sn)
        (
            dk1,
            dk2,
            dk3,
            _,
            thdd,
            p11,
            p12,
            p21,
            p22,
            fa,
            fb,
            s1,
            s2,
            qr1d,
            qr2d,
            acc1,
            u2,
            m12,
            i11,
            i12,
            i22,
            c12,
            _de2,
            e2,
        ) = r
        gamma, alpha1, l2 = self._gamma, self._alpha1, self._l2
        m11, m22 = self._m11, self._m22
        # u1 (2.35): least squares of P₁u₁ = −s − P₂u₂
        u1 = -(p11 * (s1 + p12 * u2) + p21 * (s2 + p22 * u2)) / (p11 * p11 + p21 * p21)
        f1 = fa * s1 + fb * s2  # F₁ = F_1m s (2.17)
        f2 = -alpha1 * (p11 * s1 + p21 * s2)  # F₂ = −α₁P₁ᵀs (2.22)–(2.23)
        # upper row of (2.2), G₁ = 0 for the cart
        qr2dd = thdd - l2 * (pendulum_rate_radps - dthd)
        volts = (
            m11 * acc1
            + m12 * qr2dd
            + self._a3 * qr1d
            + c12 * qr2d
            - gamma * (m11 * s1 + m12 * s2)
            + u1
            + f1
            + f2
        )
        # advance the controller state
        T = period_s
        if self._rk4:
            n1, n2, n3, n4, n5 = self._rk4_step(
                k1, k2, k3, thd, dthd, r, th, dth, e1, de1, ddx_d_mps2, dx_d_mps, c, sn, T
            )
        else:
            n1, n2, n3 = k1 + T * dk1, k2 + T * dk2, k3 + T * dk3
            n4, n5 = thd + T * dthd, dthd + T * thdd
        n1, n2, n3 = self._bound_kd(n1, n2, n3)
        del e2, m22
        return self._finish(k1, k2, k3, thd, dthd, thdd, p11, p21, i11, i12, i22, s1, s2, u1, u2, f1, f2,
                            volts, n1, n2, n3, n4, n5, record)  # fmt: skip

    def _finish(
        self, k1: float, k2: float, k3: float, thd: float, dthd: float, thdd: float, p11: float, p21: float,
        i11: float, i12: float, i22: float, s1: float, s2: float, u1: float, u2: float, f1: float, f2: float,
        volts: float, n1: float, n2: float, n3: float, n4: float, n5: float, record: list[float],
    ) -> float:  # fmt: skip
        """The Lemma 2.1 quantities, the finiteness check, the state advanced and the record written."""
        # Lemma 2.1: c1 = λ_min(K_D), c2 = c4 = ‖K_D‖, c3 = λ_min(K_v), δ = ‖M⁻¹u‖, B (2.53)
        gamma, alpha1 = self._gamma, self._alpha1
        c1, c2 = sym2_eig(k1, k2, k3)
        a3 = self._a3
        kv11 = alpha1 * p11 * p11 + gamma * k1 + a3 * p11
        kv12 = alpha1 * p11 * p21 + gamma * k2 + 0.5 * a3 * p21
        kv22 = alpha1 * p21 * p21 + gamma * k3
        c3 = sym2_eig(kv11, kv12, kv22)[0]
        delta = math.hypot(i11 * u1 + i12 * u2, i12 * u1 + i22 * u2)
        bound = c2 / c3 * math.sqrt(c2 / c1) * delta * self._inv_theta if c3 > 0.0 and c1 > 0.0 else 0.0
        if not math.isfinite(volts + n1 + n2 + n3 + n4 + n5 + bound):
            raise ControllerFault(
                f"DLA produced a non-finite value (command {volts!r}, K_D next ({n1!r}, {n2!r}, {n3!r}))"
            )
        self.kd11, self.kd12, self.kd22 = n1, n2, n3
        self.theta_d_rad, self.dtheta_d_radps = n4, n5
        b = self._b
        record[I_THETA_D] = thd
        record[I_DTHETA_D] = dthd
        record[I_DDTHETA_D] = thdd
        record[I_KD11] = k1
        record[I_KD12] = k2
        record[I_KD22] = k3
        record[I_S1] = s1
        record[I_S2] = s2
        record[I_U1] = u1 * b
        record[I_U2] = u2 * b
        record[I_F1] = f1 * b
        record[I_F2] = f2 * b
        record[I_S_NORM] = math.hypot(s1, s2)
        record[I_C1] = c1
        record[I_C2] = c2
        record[I_C3] = c3
        record[I_DELTA] = delta
        record[I_BOUND] = bound
        return volts

    def _rk4_step(
        self,
        k1: float,
        k2: float,
        k3: float,
        thd: float,
        dthd: float,
        r0: tuple[float, ...],
        th: float,
        dth: float,
        e1: float,
        de1: float,
        ddxd: float,
        dxd: float,
        c: float,
        sn: float,
        T: float,
    ) -> tuple[float, float, float, float, float]:
        """Classic RK4 of (K_D, θ_d, θ̇_d) over one tick with the plant state and x_d held."""
        a = r0[:5]
        slopes = []
        slope = a
        for scale in (0.5 * T, 0.5 * T, T):  # the classic RK4 stages b, c, d
            slope = self._rates(
                k1 + scale * slope[0],
                k2 + scale * slope[1],
                k3 + scale * slope[2],
                thd + scale * slope[3],
                dthd + scale * slope[4],
                th,
                dth,
                e1,
                de1,
                ddxd,
                dxd,
                c,
                sn,
            )[:5]
            slopes.append(slope)
        b, cc, d = slopes
        w = T / 6.0
        z = (k1, k2, k3, thd, dthd)
        out = [z[i] + w * (a[i] + 2.0 * b[i] + 2.0 * cc[i] + d[i]) for i in range(5)]
        return out[0], out[1], out[2], out[3], out[4]

    def _bound_kd(self, n1: float, n2: float, n3: float) -> tuple[float, float, float]:
        kf1, kf2, kf3 = self._kf
        d1, d2, d3 = n1 - kf1, n2 - kf2, n3 - kf3
        if self._robust:
            if not math.isfinite(d1 + d2 + d3):
                raise ControllerFault(f"DLA: K_D step is not finite ({n1!r}, {n2!r}, {n3!r})")
            sigma = radial_kd_scale(
                self._kf, (d1, d2, d3), self.params.kd_box_ratio, self.params.kd_min_det_ratio
            )
            if sigma < 1.0:
                return kf1 + sigma * d1, kf2 + sigma * d2, kf3 + sigma * d3
            return n1, n2, n3
        lim = self.params.kd_fault_ratio
        if (
            abs(d1) > lim * abs(kf1)
            or abs(d2) > lim * max(abs(kf2), 1e-12)
            or abs(d3) > lim * abs(kf3)
            or not (n1 > 0.0 and n1 * n3 - n2 * n2 > 0.0)
        ):
            raise ControllerFault(
                f"DLA: K_D ran away from K_Df: [[{n1:.4g}, {n2:.4g}], [{n2:.4g}, {n3:.4g}]] "
                f"(limit ±{lim:g}×|K_Df| per entry, positive definite)"
            )
        return n1, n2, n3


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


def cart_law_from_config(
    plant: CartPendulumParams, dla: DlaParams, coriolis: Literal["physical", "appendix"] | None = None
) -> DlaLaw:
    """The generic law on the cart model (5.26) with the cart stabiliser (5.32) and ``dla``'s constants."""
    model = CartPendulumModel(plant, coriolis if coriolis is not None else dla.coriolis)
    return DlaLaw(
        StabilisedModel(model, CartStabiliser(plant, dla.lambda_, dla.gamma)),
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
