"""Fitting the drive from step tests on blocks: the thesis's two-stage method and a joint position fit.

(a) **Thesis method** (Chapter 5, around Figure 5.3): per step, A3 from the steady-state velocity
    (5.27) with ẍ = 0, A3 = A4·V / ẋ_ss; then A2 by least squares of (5.28) against finite-difference
    velocities; both averaged over the steps. A4 is not identifiable from steps alone (only A4/A3 and
    A4/A2 are) and comes from the config. Coulomb friction F_c lowers the steady velocity to
    (A4·V − F_c)/A3, so this method over-estimates A3 by the factor A4·V/(A4·V − F_c) (most at the
    smallest step), and A2 with it.
(b) **Joint fit**: A2, A3 and the Coulomb level per direction, fitted to the encoder *positions* of all
    steps at once by integrating A2·ẍ + A3·ẋ + F_c·sign(ẋ) = A4·V exactly under the loop's zero-order
    hold (:mod:`sysid.onblocks`), with a position offset per step (the encoder's quantisation grid).
    Intervals from the Jacobian and the residual variance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from labd.core.errors import FitError
from sysid.data import FloatArray, OnBlocksData, StepWindow, find_steps
from sysid.onblocks import DriveParams, drive_from_vector, simulate_on_blocks

#: two-sided 95 % normal quantile (thousands of samples: Student's t is the same to 3 digits)
Z95 = 1.959963984540054


@dataclass(frozen=True)
class FitSettings:
    """How strict the step checks are (defaults from ``[sysid.step]``)."""

    steady_window_s: float = 0.5
    steady_tolerance: float = 0.01
    min_move_counts: float = 3.0  # a step that moves the cart less than this never moved
    rest_tolerance_counts: float = 2.0  # allowed drift just before a step (quantisation, noise)


@dataclass(frozen=True)
class StepSeries:
    """The steps of one or more runs, with the run each came from."""

    items: tuple[tuple[OnBlocksData, StepWindow], ...]

    @classmethod
    def from_data(cls, runs: Sequence[OnBlocksData]) -> StepSeries:
        items: list[tuple[OnBlocksData, StepWindow]] = []
        for data in runs:
            for step in find_steps(data, first_number=len(items) + 1):
                items.append((data, step))
        if not items:
            raise FitError("no steps found in the given runs")
        a4 = {round(d.a4_n_per_v, 12) for d, _ in items}
        if len(a4) > 1:
            raise FitError(
                f"the runs were made with different A4 values ({sorted(a4)} N/V): fit them separately"
            )
        return cls(tuple(items))

    @property
    def a4_n_per_v(self) -> float:
        return self.items[0][0].a4_n_per_v

    def __len__(self) -> int:
        return len(self.items)


# --- per-step measurements -----------------------------------------------------------------------


@dataclass(frozen=True)
class StepMeasurement:
    """What one step shows before any model: steady velocity and finite-difference velocities."""

    step: StepWindow
    v_ss_mps: float  # steady-state velocity: slope of position over the steady window
    steady_change: float  # relative velocity change across the steady window
    t_mid_s: FloatArray  # finite-difference times (midpoints), s after the step began
    v_fd_mps: FloatArray  # finite-difference velocity (x_{k+1} − x_k)/Δt, as the thesis did


def measure_step(data: OnBlocksData, step: StepWindow, settings: FitSettings) -> StepMeasurement:
    """Check a step (saturation, movement, rest before, steady state) and measure it; FitError names it."""
    t, x = data.t_s, data.x_m
    a, b = step.i_on, step.i_off
    count = 1.0 / data.counts_per_m
    n_sat = int(data.saturated[a:b].sum())
    if n_sat:
        raise FitError(
            f"{step.name}: the amplifier saturated on {n_sat} of {b - a} ticks: the step's response is "
            f"not that of (5.27); use a smaller voltage"
        )
    _check_amplifier(data, step)
    noise = data.noise_counts  # tolerances widen with encoder noise (0 for a clean quadrature count)
    pre = x[step.i_start : a + 1]
    drift = abs(float(np.polyfit(t[step.i_start : a + 1], pre, 1)[0])) * (t[a] - t[step.i_start])
    if drift > (settings.rest_tolerance_counts + 4.0 * noise) * count:
        raise FitError(
            f"{step.name}: the cart was still moving when the step began "
            f"({drift / count:.0f} counts in the last {t[a] - t[step.i_start]:.2f} s): "
            f"make the rest longer"
        )
    last = min(b, len(x) - 1)
    moved = float(np.mean(x[max(a + 1, last - 4) : last + 1]) - np.mean(pre))
    if abs(moved) < (settings.min_move_counts + 6.0 * noise) * count:
        force = data.a4_n_per_v * step.volts
        raise FitError(
            f"{step.name}: the cart never moved ({abs(moved) / count:.0f} counts in {t[last] - t[a]:.2f} s): "
            f"A4·V = {force:+.2f} N is below the breakaway friction; use a larger step"
        )
    if math.copysign(1.0, moved) != math.copysign(1.0, step.volts):
        raise FitError(
            f"{step.name}: the cart moved against the command ({moved * 1e3:+.1f} mm): check the wiring"
        )
    # positions at samples a+1 … last result from the step volts alone
    t_end = t[last]
    window_s = min(settings.steady_window_s, 0.5 * (t_end - t[a]))
    sel = np.arange(a + 1, last + 1)
    sel = sel[t[sel] >= t_end - window_s]
    if len(sel) < 8:
        raise FitError(f"{step.name}: only {len(sel)} samples in the steady window: the step is too short")
    half = len(sel) // 2
    v1 = float(np.polyfit(t[sel[:half]], x[sel[:half]], 1)[0])
    v2 = float(np.polyfit(t[sel[half:]], x[sel[half:]], 1)[0])
    v_ss = float(np.polyfit(t[sel], x[sel], 1)[0])
    change = abs(v2 - v1) / max(abs(v_ss), 1e-12)
    if change > settings.steady_tolerance:
        p = data.config.rig.plant
        raise FitError(
            f"{step.name}: did not reach steady state: the velocity still changed {change:.1%} across the "
            f"last {window_s:.2f} s (allowed {settings.steady_tolerance:.1%}); make the steps longer "
            f"(--duration-each; at least ~5·A2/A3 = {5 * p.a2_kg / p.a3_ns_per_m:.1f} s with the "
            f"config's values)"
        )
    idx = np.arange(a, last + 1)
    dt = np.diff(t[idx])
    return StepMeasurement(
        step=step,
        v_ss_mps=v_ss,
        steady_change=change,
        t_mid_s=(t[idx[:-1]] + 0.5 * dt) - t[a],
        v_fd_mps=np.diff(x[idx]) / dt,
    )


def _check_amplifier(data: OnBlocksData, step: StepWindow) -> None:
    """The simulated amplifier clips at its supply: a step that asks for more is saturated."""
    backend = str(data.metadata.get("backend") or data.config.backend)
    if backend != "sim":
        return
    amp = data.config.sim.amplifier
    motor_v = abs(step.volts) * amp.gain
    if motor_v > amp.max_output_v:
        raise FitError(
            f"{step.name}: the amplifier saturated: {abs(step.volts):g} V × gain {amp.gain:g} = "
            f"{motor_v:g} V at the motor is above its {amp.max_output_v:g} V supply limit; "
            f"use a smaller voltage"
        )


# --- (a) the thesis method -------------------------------------------------------------------------


@dataclass(frozen=True)
class ThesisStepFit:
    step: StepWindow
    v_ss_mps: float
    a3_ns_per_m: float  # A4·V / ẋ_ss  (5.27 with ẍ = 0)
    a2_kg: float  # least squares of (5.28) with that A3
    rms_velocity_residual_mps: float


@dataclass(frozen=True)
class ThesisFit:
    """The thesis's two-stage fit, per step and averaged over the steps (A4 from the config)."""

    steps: tuple[ThesisStepFit, ...]
    a4_n_per_v: float

    @property
    def a2_kg(self) -> float:
        return float(np.mean([s.a2_kg for s in self.steps]))

    @property
    def a3_ns_per_m(self) -> float:
        return float(np.mean([s.a3_ns_per_m for s in self.steps]))


def thesis_velocity(
    t_s: FloatArray, volts: float, a2_kg: float, a3_ns_per_m: float, a4_n_per_v: float
) -> FloatArray:
    """(5.28): ẋ = (A4/A3)(1 − exp(−(A3/A2)(t − t0)))·V for t ≥ t0 (the thesis prints the exponent's sign
    wrongly; the solution of (5.27) decays)."""
    return (a4_n_per_v / a3_ns_per_m) * volts * (1.0 - np.exp(-(a3_ns_per_m / a2_kg) * np.maximum(t_s, 0.0)))


def fit_thesis(measurements: Sequence[StepMeasurement], a4_n_per_v: float) -> ThesisFit:
    out: list[ThesisStepFit] = []
    for m in measurements:
        a3 = a4_n_per_v * m.step.volts / m.v_ss_mps
        if not (math.isfinite(a3) and a3 > 0):
            raise FitError(f"{m.step.name}: steady velocity {m.v_ss_mps:+.4f} m/s gives no positive A3")

        def resid(p: FloatArray, m: StepMeasurement = m, a3: float = a3) -> FloatArray:
            return thesis_velocity(m.t_mid_s, m.step.volts, math.exp(p[0]), a3, a4_n_per_v) - m.v_fd_mps

        # the time constant A2/A3: start from the 63 % rise time of the measured velocity
        rise = m.t_mid_s[np.argmax(np.abs(m.v_fd_mps) >= 0.632 * abs(m.v_ss_mps))]
        tau0 = max(float(rise), 1e-3)
        res = least_squares(resid, [math.log(a3 * tau0)], method="lm")
        a2 = math.exp(float(res.x[0]))
        if not res.success or not math.isfinite(a2):
            raise FitError(f"{m.step.name}: the thesis (5.28) fit failed: {res.message}")
        rms = float(np.sqrt(np.mean(res.fun**2)))
        out.append(ThesisStepFit(m.step, m.v_ss_mps, a3, a2, rms))
    return ThesisFit(tuple(out), a4_n_per_v)


# --- (b) the joint position fit -----------------------------------------------------------------------


@dataclass(frozen=True)
class JointStepResidual:
    step: StepWindow
    t_s: FloatArray  # s after the step began
    x_meas_m: FloatArray
    x_model_m: FloatArray  # includes the fitted offset
    v_model_mps: FloatArray

    @property
    def residual_m(self) -> FloatArray:
        return self.x_meas_m - self.x_model_m

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.residual_m**2)))


@dataclass(frozen=True)
class JointFit:
    """A2, A3 and Coulomb levels from all steps' positions; intervals are 95 % (Jacobian × residual σ)."""

    a2_kg: float
    a3_ns_per_m: float
    a4_n_per_v: float
    coulomb_pos_n: float | None  # None when no step ran in that direction
    coulomb_neg_n: float | None
    ci95: dict[str, tuple[float, float]]
    residual_rms_m: float
    residual_max_m: float
    n_samples: int
    n_parameters: int
    nfev: int
    steps: tuple[JointStepResidual, ...] = field(repr=False)

    def drive(self) -> DriveParams:
        return DriveParams(
            self.a2_kg,
            self.a3_ns_per_m,
            self.a4_n_per_v,
            self.coulomb_pos_n or 0.0,
            self.coulomb_neg_n or 0.0,
        )


def steady_state_line(
    measurements: Sequence[StepMeasurement], a4_n_per_v: float
) -> tuple[float, float | None, float | None]:
    """|A4·V| = A3·|ẋ_ss| + F_c per direction, by linear least squares (the joint fit's start)."""
    rows, rhs = [], []
    has_pos = any(m.step.volts > 0 for m in measurements)
    has_neg = any(m.step.volts < 0 for m in measurements)
    for m in measurements:
        rows.append([abs(m.v_ss_mps), float(m.step.volts > 0), float(m.step.volts < 0)])
        rhs.append(abs(a4_n_per_v * m.step.volts))
    a = np.array(rows)[:, [True, has_pos, has_neg]]
    if np.linalg.matrix_rank(a) < a.shape[1]:
        # one level per direction: the steady state cannot split A3 from F_c; start from no friction
        a3 = float(np.mean(np.array(rhs) / np.abs([m.v_ss_mps for m in measurements])))
        return a3, (0.0 if has_pos else None), (0.0 if has_neg else None)
    sol = np.linalg.lstsq(a, np.array(rhs), rcond=None)[0]
    it = iter(sol[1:])
    fc_pos = max(float(next(it)), 0.0) if has_pos else None
    fc_neg = max(float(next(it)), 0.0) if has_neg else None
    return float(sol[0]), fc_pos, fc_neg


def fit_joint(
    series: StepSeries,
    measurements: Sequence[StepMeasurement],
    thesis: ThesisFit,
    *,
    fit_offsets: bool = False,
) -> JointFit:
    """Fit the positions of every step window (rest before, step, rest after) from rest at the measured
    position. ``fit_offsets`` adds a free position offset per step (the encoder grid); off by default,
    because a free offset trades against the slow start near breakaway and hides it."""
    a4 = series.a4_n_per_v
    windows = []
    for data, step in series.items:
        idx = slice(step.i_start, step.i_end)
        t = data.t_s[idx] - data.t_s[step.i_on]
        windows.append((step, t, data.x_m[idx], data.volts[idx]))
    a3_0, fc_pos_0, fc_neg_0 = steady_state_line(measurements, a4)
    if not a3_0 > 0:
        a3_0 = thesis.a3_ns_per_m
    a2_0 = thesis.a2_kg * a3_0 / thesis.a3_ns_per_m  # keep the thesis fit's time constant
    has_pos, has_neg = fc_pos_0 is not None, fc_neg_0 is not None
    min_force = {
        s: min((abs(a4 * st.volts) for _, st in series.items if (st.volts > 0) == (s > 0)), default=0.0)
        for s in (1, -1)
    }
    names = (
        ["a2_kg", "a3_ns_per_m"]
        + (["coulomb_pos_n"] if has_pos else [])
        + (["coulomb_neg_n"] if has_neg else [])
    )
    n_phys = len(names)
    p0: list[float] = [a2_0, a3_0]
    p0 += [fc_pos_0] if fc_pos_0 is not None else []
    p0 += [fc_neg_0] if fc_neg_0 is not None else []
    lower = [1e-6, 1e-6] + [0.0] * (n_phys - 2)
    upper = (
        [np.inf, np.inf]
        + ([0.999 * min_force[1]] if has_pos else [])
        + ([0.999 * min_force[-1]] if has_neg else [])
    )
    p0 = [
        min(max(v, lo + 1e-9), hi * 0.99 if math.isfinite(hi) else v)
        for v, lo, hi in zip(p0, lower, upper, strict=True)
    ]
    n_off = len(windows) if fit_offsets else 0

    def offset(p: FloatArray, k: int) -> float:
        return float(p[n_phys + k]) if fit_offsets else 0.0

    def unpack(p: FloatArray) -> DriveParams:
        return drive_from_vector(p[:n_phys], a4, has_pos=has_pos, has_neg=has_neg)

    def models(p: FloatArray) -> list[tuple[FloatArray, FloatArray]]:
        drive = unpack(p)
        return [simulate_on_blocks(t - t[0], v, drive, x0_m=float(x[0])) for _, t, x, v in windows]

    def resid(p: FloatArray) -> FloatArray:
        parts = []
        for k, ((xm, _), (_, _, x, _)) in enumerate(zip(models(p), windows, strict=True)):
            parts.append(x - xm - offset(p, k))
        return np.concatenate(parts)

    res = least_squares(
        resid,
        np.array(p0 + [0.0] * n_off),
        bounds=(lower + [-np.inf] * n_off, upper + [np.inf] * n_off),
        x_scale=np.array([a2_0, a3_0] + [max(v, 0.1) for v in p0[2:]] + [1e-4] * n_off),
        method="trf",
    )
    if not res.success:
        raise FitError(f"joint fit did not converge: {res.message}")
    r = res.fun
    n, n_par = len(r), len(res.x)
    steps_out: list[JointStepResidual] = []
    for k, ((xm, vm), (step, t, x, _)) in enumerate(zip(models(res.x), windows, strict=True)):
        steps_out.append(JointStepResidual(step, t, x, xm + offset(res.x, k), vm))

    jac = np.asarray(res.jac)
    sigma2 = float(r @ r) / max(n - n_par, 1) * autocorrelation_inflation([w.residual_m for w in steps_out])
    cov = np.linalg.pinv(jac.T @ jac) * sigma2
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not np.all(np.isfinite(se[:n_phys])):
        raise FitError("joint fit: the parameters are not identifiable from these steps (singular Jacobian)")
    ci = {
        name: (float(res.x[i] - Z95 * se[i]), float(res.x[i] + Z95 * se[i])) for i, name in enumerate(names)
    }
    for i, name in enumerate(names[2:], start=2):
        if res.active_mask[i] != 0:
            raise FitError(
                f"joint fit: {name} ended on its bound ({res.x[i]:.3g} N): the friction level is not "
                f"identified by these steps"
            )
    drive = unpack(res.x)
    return JointFit(
        a2_kg=drive.a2_kg,
        a3_ns_per_m=drive.a3_ns_per_m,
        a4_n_per_v=a4,
        coulomb_pos_n=drive.coulomb_pos_n if has_pos else None,
        coulomb_neg_n=drive.coulomb_neg_n if has_neg else None,
        ci95=ci,
        residual_rms_m=float(np.sqrt(np.mean(r**2))),
        residual_max_m=float(np.max(np.abs(r))),
        n_samples=n,
        n_parameters=n_par,
        nfev=int(res.nfev),
        steps=tuple(steps_out),
    )


def autocorrelation_inflation(residuals: Sequence[FloatArray]) -> float:
    """Variance inflation (1 + ρ)/(1 − ρ) for residuals with lag-1 autocorrelation ρ (an AR(1) model).

    Position residuals are dominated by slow model error (the Stribeck rise of friction near rest, the
    chain), not by independent noise; without this the Jacobian intervals would be far too narrow.
    """
    num = sum(float(r[1:] @ r[:-1]) for r in residuals if len(r) > 1)
    den = sum(float(r @ r) for r in residuals)
    rho = min(max(num / den, 0.0), 0.999) if den > 0 else 0.0
    return (1.0 + rho) / (1.0 - rho)


# --- both ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepFitResult:
    """Both fits of one step series."""

    series: StepSeries
    measurements: tuple[StepMeasurement, ...]
    thesis: ThesisFit
    joint: JointFit

    def summary(self) -> dict[str, object]:
        """The figures ``--json`` prints (and the parameter set records)."""
        j, th = self.joint, self.thesis
        return {
            "A2": j.a2_kg,
            "A3": j.a3_ns_per_m,
            "A4": j.a4_n_per_v,
            "A4_source": "config rig.plant.a4_n_per_v (not identifiable from steps; not fitted)",
            "coulomb_pos_n": j.coulomb_pos_n,
            "coulomb_neg_n": j.coulomb_neg_n,
            "thesis_A2": th.a2_kg,
            "thesis_A3": th.a3_ns_per_m,
            "intervals": {k: list(v) for k, v in j.ci95.items()},
            "interval_level": 0.95,
            "residual_rms_m": j.residual_rms_m,
            "residual_max_m": j.residual_max_m,
            "steps": [
                {
                    "step": m.step.number,
                    "volts": m.step.volts,
                    "run": m.step.run_label,
                    "v_ss_mps": m.v_ss_mps,
                    "thesis_A2": t.a2_kg,
                    "thesis_A3": t.a3_ns_per_m,
                    "thesis_rms_velocity_residual_mps": t.rms_velocity_residual_mps,
                    "joint_rms_position_residual_m": r.rms_m,
                }
                for m, t, r in zip(self.measurements, th.steps, j.steps, strict=True)
            ],
        }


def fit_steps(runs: Sequence[OnBlocksData], settings: FitSettings | None = None) -> StepFitResult:
    """Check every step, then fit both ways. Raises FitError naming the step that cannot be used."""
    if settings is None:
        cfg = runs[0].config.sysid.step if runs else None
        settings = (
            FitSettings(cfg.steady_window_s, cfg.steady_tolerance) if cfg is not None else FitSettings()
        )
    series = StepSeries.from_data(runs)
    measurements = tuple(measure_step(d, s, settings) for d, s in series.items)
    thesis = fit_thesis(measurements, series.a4_n_per_v)
    joint = fit_joint(series, measurements, thesis)
    return StepFitResult(series, measurements, thesis, joint)
