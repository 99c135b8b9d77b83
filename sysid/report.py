"""Reports: per-step PNGs like the thesis's Figure 5.3 (measured and fitted velocity, residuals) and
summary tables for the terminal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from sysid.fit import StepFitResult, thesis_velocity
from sysid.friction import FrictionFit


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on a lab server
    import matplotlib.pyplot as plt

    return plt


def plot_steps(result: StepFitResult, out_dir: Path, *, prefix: str = "step") -> list[Path]:
    """One PNG per step: FD velocity, the joint model's velocity and the thesis (5.28) curve; residuals."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    j, th = result.joint, result.thesis
    for m, tfit, jr in zip(result.measurements, th.steps, j.steps, strict=True):
        step = m.step
        fig, (ax_v, ax_r) = plt.subplots(
            2, 1, figsize=(8, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
        )
        t_model = jr.t_s
        t_fd = 0.5 * (t_model[1:] + t_model[:-1])
        v_fd = np.diff(jr.x_meas_m) / np.diff(t_model)
        ax_v.plot(t_fd, v_fd, ".", ms=2, color="0.55", label="measured (finite difference of counts)")
        ax_v.plot(
            t_model,
            jr.v_model_mps,
            "-",
            color="C0",
            lw=1.6,
            label=f"joint fit: A2 = {j.a2_kg:.4g} kg, A3 = {j.a3_ns_per_m:.4g} N·s/m",
        )
        t_step = m.t_mid_s
        ax_v.plot(
            t_step,
            thesis_velocity(t_step, step.volts, tfit.a2_kg, tfit.a3_ns_per_m, th.a4_n_per_v),
            "--",
            color="C1",
            lw=1.4,
            label=f"thesis (5.28) this step: A2 = {tfit.a2_kg:.4g}, A3 = {tfit.a3_ns_per_m:.4g}",
        )
        ax_v.axhline(m.v_ss_mps, color="C1", lw=0.6, ls=":")
        ax_v.set_ylabel("cart velocity (m/s)")
        ax_v.set_title(
            f"Step {step.number}: {step.volts:+.3g} V (DAQ), A4 = {th.a4_n_per_v:.4g} N/V from the config"
        )
        ax_v.legend(loc="best", fontsize=8)
        ax_v.grid(alpha=0.3)
        ax_r.plot(t_model, jr.residual_m * 1e3, "-", color="C0", lw=1.0, label="joint fit: position residual")
        count_mm = 1e3 / result.series.items[0][0].counts_per_m
        ax_r.axhspan(-0.5 * count_mm, 0.5 * count_mm, color="0.85", label="± half an encoder count")
        ax_r.set_ylabel("measured − model (mm)")
        ax_r.set_xlabel("time since the step began (s)")
        ax_r.legend(loc="best", fontsize=8)
        ax_r.grid(alpha=0.3)
        fig.tight_layout()
        path = out_dir / f"{prefix}-{step.number:02d}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_friction(fit: FrictionFit, out_dir: Path, *, prefix: str = "ramp") -> list[Path]:
    """One PNG per ramp: command, measured and fitted velocity with the breakaway marked; residuals."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for b, rr in zip(fit.breakaways, fit.ramps, strict=True):
        fig, (ax_v, ax_r) = plt.subplots(
            2, 1, figsize=(8, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
        )
        t = rr.t_s
        v_fd = np.diff(rr.x_meas_m) / np.diff(t)
        ax_v.plot(0.5 * (t[1:] + t[:-1]), v_fd, ".", ms=2, color="0.55", label="measured velocity")
        ax_v.plot(t, rr.v_model_mps, "-", color="C0", label="fit (Coulomb + viscous)")
        ax_c = ax_v.twinx()
        ax_c.plot(t, rr.volts, "-", color="C3", lw=0.8, label="command (V)")
        ax_c.set_ylabel("command (DAQ V)", color="C3")
        ax_v.set_ylabel("cart velocity (m/s)")
        ax_v.set_title(
            f"Ramp {b.ramp.number} ({b.ramp.direction}): breakaway {abs(b.breakaway_n):.3g} N at "
            f"{b.breakaway_volts:+.3g} V (t = 0)"
        )
        ax_v.legend(loc="upper left", fontsize=8)
        ax_v.grid(alpha=0.3)
        ax_r.plot(t, rr.residual_m * 1e3, color="C0", lw=1.0)
        ax_r.set_ylabel("measured − model (mm)")
        ax_r.set_xlabel("time since breakaway (s)")
        ax_r.grid(alpha=0.3)
        fig.tight_layout()
        path = out_dir / f"{prefix}-{b.ramp.number:02d}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _ci(fit_ci: dict[str, tuple[float, float]], key: str) -> str:
    lo_hi = fit_ci.get(key)
    if lo_hi is None:
        return ""
    lo, hi = lo_hi
    return f"± {0.5 * (hi - lo):.3g}"


def step_table(result: StepFitResult, *, parameter_set: str | None) -> Table:
    j, th = result.joint, result.thesis
    table = Table(title="drive identification on blocks (A4 from the config, not fitted)")
    for col in ("quantity", "joint fit", "95 % interval", "thesis method", "unit"):
        table.add_column(col, justify="left" if col in ("quantity", "unit") else "right")
    table.add_row("A2 (drive inertia)", f"{j.a2_kg:.5g}", _ci(j.ci95, "a2_kg"), f"{th.a2_kg:.5g}", "kg")
    table.add_row(
        "A3 (damping)", f"{j.a3_ns_per_m:.5g}", _ci(j.ci95, "a3_ns_per_m"), f"{th.a3_ns_per_m:.5g}", "N·s/m"
    )
    table.add_row("A4 (config)", f"{j.a4_n_per_v:.5g}", "", f"{th.a4_n_per_v:.5g}", "N/V")
    for key, label in (("coulomb_pos_n", "Coulomb, forward"), ("coulomb_neg_n", "Coulomb, backward")):
        value = getattr(j, key)
        table.add_row(label, "—" if value is None else f"{value:.4g}", _ci(j.ci95, key), "(ignored)", "N")
    table.add_row(
        "position residual RMS / max",
        f"{j.residual_rms_m * 1e3:.3g} / {j.residual_max_m * 1e3:.3g}",
        "",
        "",
        "mm",
    )
    table.caption = f"parameter set: {parameter_set}" if parameter_set else "no parameter set written"
    return table


def per_step_table(result: StepFitResult) -> Table:
    table = Table(title="per step")
    for col in ("step", "volts", "ẋ_ss (m/s)", "thesis A3", "thesis A2", "joint residual RMS (mm)"):
        table.add_column(col, justify="right")
    for m, t, r in zip(result.measurements, result.thesis.steps, result.joint.steps, strict=True):
        table.add_row(
            str(m.step.number),
            f"{m.step.volts:+.3g}",
            f"{m.v_ss_mps:+.4f}",
            f"{t.a3_ns_per_m:.4g}",
            f"{t.a2_kg:.4g}",
            f"{r.rms_m * 1e3:.3g}",
        )
    return table


def friction_table(fit: FrictionFit, *, parameter_set: str | None) -> Table:
    table = Table(title="friction on blocks (A4 from the config)")
    for col in ("direction", "breakaway (static)", "sliding (Coulomb)", "95 % interval", "unit"):
        table.add_column(col, justify="left" if col in ("direction", "unit") else "right")
    for direction, static, coulomb, key in (
        ("forward", fit.static_pos_n, fit.coulomb_pos_n, "coulomb_pos_n"),
        ("backward", fit.static_neg_n, fit.coulomb_neg_n, "coulomb_neg_n"),
    ):
        table.add_row(
            direction,
            "—" if static is None else f"{static:.4g}",
            "—" if coulomb is None else f"{coulomb:.4g}",
            _ci(fit.ci95, key),
            "N",
        )
    table.caption = (
        f"A2 = {fit.a2_kg:.4g} kg, A3 = {fit.a3_ns_per_m:.4g} N·s/m fitted alongside; residual RMS "
        f"{fit.residual_rms_m * 1e3:.3g} mm; "
        + (f"parameter set: {parameter_set}" if parameter_set else "no set written")
    )
    return table


def print_tables(console: Console, *tables: Table) -> None:
    for t in tables:
        console.print(t)
