"""Friction identification on blocks: slow ramps 0 → ±peak → 0 in each direction (docs/sysid.md).

Breakaway (static) level: the force A4·V at which a cart at rest starts to move — on blocks nothing
else pushes it, so the holding force is the motor's. Sliding (Coulomb) level per direction: a fit of
the ramp's encoder positions after breakaway to A2·ẍ + A3·ẋ + F_c·sign(ẋ) = A4·V (the same exact model
as the step fit), with A2, A3 and both Coulomb levels free. A4 comes from the config.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from labd.core.errors import FitError
from sysid.data import FloatArray, OnBlocksData, RampWindow, find_ramps
from sysid.fit import Z95, autocorrelation_inflation
from sysid.onblocks import DriveParams, drive_from_vector, simulate_on_blocks


@dataclass(frozen=True)
class RampBreakaway:
    ramp: RampWindow
    i_break: int  # last tick with the cart at rest
    breakaway_volts: float
    breakaway_n: float  # A4·V at breakaway (signed)
    t_break_s: float  # s after the ramp began


@dataclass(frozen=True)
class RampResidual:
    ramp: RampWindow
    t_s: FloatArray  # s after breakaway
    volts: FloatArray
    x_meas_m: FloatArray
    x_model_m: FloatArray
    v_model_mps: FloatArray

    @property
    def residual_m(self) -> FloatArray:
        return self.x_meas_m - self.x_model_m


@dataclass(frozen=True)
class FrictionFit:
    """Breakaway and sliding levels per direction (newtons, positive numbers)."""

    static_pos_n: float | None
    static_neg_n: float | None
    coulomb_pos_n: float | None
    coulomb_neg_n: float | None
    a2_kg: float
    a3_ns_per_m: float
    a4_n_per_v: float
    ci95: dict[str, tuple[float, float]]
    residual_rms_m: float
    breakaways: tuple[RampBreakaway, ...]
    ramps: tuple[RampResidual, ...] = field(repr=False)
    labels: tuple[str, ...] = ()

    def summary(self) -> dict[str, object]:
        return {
            "static_pos_n": self.static_pos_n,
            "static_neg_n": self.static_neg_n,
            "coulomb_pos_n": self.coulomb_pos_n,
            "coulomb_neg_n": self.coulomb_neg_n,
            "A2": self.a2_kg,
            "A3": self.a3_ns_per_m,
            "A4": self.a4_n_per_v,
            "A4_source": "config rig.plant.a4_n_per_v (not fitted)",
            "intervals": {k: list(v) for k, v in self.ci95.items()},
            "interval_level": 0.95,
            "residual_rms_m": self.residual_rms_m,
            "ramps": [
                {
                    "ramp": b.ramp.number,
                    "direction": b.ramp.direction,
                    "peak_volts": b.ramp.peak_volts,
                    "breakaway_volts": b.breakaway_volts,
                    "breakaway_n": abs(b.breakaway_n),
                    "run": b.ramp.run_label,
                }
                for b in self.breakaways
            ],
        }


def find_breakaway(data: OnBlocksData, ramp: RampWindow, *, move_counts: float = 2.0) -> RampBreakaway:
    """The last tick before the cart moved ``move_counts`` from where it rested when the ramp began."""
    x = data.x_m
    a, b = ramp.i_on, ramp.i_off
    n_sat = int(data.saturated[a:b].sum())
    if n_sat:
        raise FitError(f"{ramp.name}: the amplifier saturated on {n_sat} ticks; use a smaller --peak-volts")
    count = 1.0 / data.counts_per_m
    noise = data.noise_counts
    pre = x[max(0, a - 20) : a + 1]
    if len(pre) > 2 and np.ptp(pre) > (2.0 + 6.0 * noise) * count:
        raise FitError(f"{ramp.name}: the cart was still moving when the ramp began: make the rest longer")
    rest = float(np.mean(pre))
    moved = np.flatnonzero(np.abs(x[a:b] - rest) >= (move_counts + 6.0 * noise) * count)
    if len(moved) == 0:
        force = data.a4_n_per_v * ramp.peak_volts
        raise FitError(
            f"{ramp.name}: the cart never broke away (A4·V reached {force:+.2f} N): raise --peak-volts"
        )
    j = a + int(moved[0])
    if np.sign(x[j] - rest) != np.sign(ramp.peak_volts):
        raise FitError(f"{ramp.name}: the cart moved against the command: check the wiring")
    i_break = j - 1
    t_b = _onset_time(data, ramp, i_break)
    k = int(np.searchsorted(data.t_s, t_b, side="right")) - 1  # volts[k] is held over [t_k, t_k+1)
    volts = float(data.volts[min(max(k, a), i_break)])
    return RampBreakaway(ramp, i_break, volts, data.a4_n_per_v * volts, float(t_b - data.t_s[a]))


def _onset_time(data: OnBlocksData, ramp: RampWindow, i_break: int, *, fit_counts: float = 20.0) -> float:
    """When the motion began, extrapolated back from its first ``fit_counts`` counts.

    Near rest friction stays close to its breakaway level (Stribeck), so the cart creeps away like a
    power of time, x ∝ (t − t_b)^p, and reaches the first counts tens of ms after it let go: on a slow
    ramp that lag is a few per cent of the breakaway force. Fitting the power law removes most of it.
    """
    t, x = data.t_s, data.x_m
    s = math.copysign(1.0, ramp.peak_volts)
    dx = s * (x - float(np.mean(x[max(0, ramp.i_on - 20) : ramp.i_on + 1])))
    beyond = np.flatnonzero(dx[i_break : ramp.i_off] >= fit_counts / data.counts_per_m)
    if len(beyond) == 0:
        return float(t[i_break])
    end = i_break + int(beyond[0])
    start = max(ramp.i_on, i_break - (end - i_break))
    tt, yy = t[start : end + 1], dx[start : end + 1]
    if len(tt) < 6:
        return float(t[i_break])

    def resid(p: FloatArray) -> FloatArray:
        return np.exp(p[1]) * np.maximum(tt - p[0], 0.0) ** p[2] - yy

    best = None
    for power in (2.0, 3.0):
        guess = [
            0.5 * (tt[0] + t[i_break]),
            math.log(max(yy[-1], 1e-9) / max(tt[-1] - tt[0], 1e-3) ** power),
            power,
        ]
        fit = least_squares(resid, guess, bounds=([tt[0], -50.0, 1.0], [t[i_break + 1], 50.0, 5.0]))
        if best is None or fit.cost < best.cost:
            best = fit
    return float(best.x[0]) if best is not None and best.success else float(t[i_break])


def fit_friction(runs: Sequence[OnBlocksData]) -> FrictionFit:
    """Breakaway levels from each ramp, sliding levels (and A2, A3) from the positions after breakaway."""
    if not runs:
        raise FitError("no friction runs given")
    a4 = runs[0].a4_n_per_v
    breaks: list[tuple[OnBlocksData, RampBreakaway]] = []
    for data in runs:
        if round(data.a4_n_per_v, 12) != round(a4, 12):
            raise FitError("the runs were made with different A4 values: fit them separately")
        for ramp in find_ramps(data):
            breaks.append((data, find_breakaway(data, ramp)))
    has_pos = any(b.ramp.peak_volts > 0 for _, b in breaks)
    has_neg = any(b.ramp.peak_volts < 0 for _, b in breaks)

    def level(sign: float) -> float | None:
        vals = [abs(b.breakaway_n) for _, b in breaks if (b.ramp.peak_volts > 0) == (sign > 0)]
        return float(np.mean(vals)) if vals else None

    static_pos, static_neg = level(1.0), level(-1.0)
    windows = []
    for data, b in breaks:
        idx = slice(b.i_break, b.ramp.i_end)
        windows.append((b.ramp, data.t_s[idx] - data.t_s[b.i_break], data.x_m[idx], data.volts[idx]))
    plant = runs[0].config.rig.plant
    names = (
        ["a2_kg", "a3_ns_per_m"]
        + (["coulomb_pos_n"] if has_pos else [])
        + (["coulomb_neg_n"] if has_neg else [])
    )
    n_phys = len(names)
    p0 = [plant.a2_kg, plant.a3_ns_per_m]
    upper = [np.inf, np.inf]
    if has_pos:
        p0.append(0.6 * (static_pos or 0.0))
        upper.append(static_pos or np.inf)
    if has_neg:
        p0.append(0.6 * (static_neg or 0.0))
        upper.append(static_neg or np.inf)

    def unpack(p: FloatArray) -> DriveParams:
        return drive_from_vector(p[:n_phys], a4, has_pos=has_pos, has_neg=has_neg)

    def models(p: FloatArray) -> list[tuple[FloatArray, FloatArray]]:
        drive = unpack(p)
        return [simulate_on_blocks(t, v, drive, x0_m=float(x[0])) for _, t, x, v in windows]

    def resid(p: FloatArray) -> FloatArray:
        return np.concatenate([x - xm for (xm, _), (_, _, x, _) in zip(models(p), windows, strict=True)])

    lower = [1e-6, 1e-6] + [0.0] * (n_phys - 2)
    res = least_squares(
        resid,
        np.array(p0),
        bounds=(lower, upper),
        x_scale=np.array([plant.a2_kg, plant.a3_ns_per_m] + [1.0] * (n_phys - 2)),
        method="trf",
    )
    if not res.success:
        raise FitError(f"friction fit did not converge: {res.message}")
    out: list[RampResidual] = []
    for (xm, vm), (ramp, t, x, v) in zip(models(res.x), windows, strict=True):
        out.append(RampResidual(ramp, t, v, x, xm, vm))
    r = res.fun
    sigma2 = (
        float(r @ r) / max(len(r) - len(res.x), 1) * autocorrelation_inflation([o.residual_m for o in out])
    )
    cov = np.linalg.pinv(np.asarray(res.jac).T @ np.asarray(res.jac)) * sigma2
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    ci = {
        name: (float(res.x[i] - Z95 * se[i]), float(res.x[i] + Z95 * se[i])) for i, name in enumerate(names)
    }
    drive = unpack(res.x)
    for name, value, static in (
        ("coulomb_pos_n", drive.coulomb_pos_n if has_pos else None, static_pos),
        ("coulomb_neg_n", drive.coulomb_neg_n if has_neg else None, static_neg),
    ):
        if value is not None and static is not None and not (0.0 < value <= static * (1 + 1e-9)):
            raise FitError(
                f"friction fit: {name} = {value:.3g} N is not between 0 and the breakaway level "
                f"{static:.3g} N"
            )
    return FrictionFit(
        static_pos_n=static_pos,
        static_neg_n=static_neg,
        coulomb_pos_n=drive.coulomb_pos_n if has_pos else None,
        coulomb_neg_n=drive.coulomb_neg_n if has_neg else None,
        a2_kg=drive.a2_kg,
        a3_ns_per_m=drive.a3_ns_per_m,
        a4_n_per_v=a4,
        ci95=ci,
        residual_rms_m=float(math.sqrt(float(np.mean(r**2)))),
        breakaways=tuple(b for _, b in breaks),
        ramps=tuple(out),
        labels=tuple(d.label for d in runs),
    )
