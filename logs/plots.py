"""Run plots (PNG, matplotlib Agg): what a lab user looks at after a run.

``write_run_plots(log, out_dir)`` writes

- ``cart.png`` — cart position x, its estimate and the desired x_d; tracking error below;
- ``pendulum.png`` — θ, its estimate and the law's θ_d;
- ``volts.png`` — the law's command, the anti-stiction feed-forward and the applied volts;
- ``sliding.png`` — ‖s‖ beside the Lemma 2.1 ultimate bound B (2.53), log scale;
- ``lateness.png`` — histogram of tick lateness, with the half-period "late" threshold.

``rerun=`` (a :class:`labd.replay.RerunResult` with overrides, or anything with ``overrides`` and
``records``) adds the recomputed command to the volts plot.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np

from labd.errors import LogError
from logs.reader import RunLog, open_log


class RerunResult(Protocol):
    """What the volts plot needs of a rerun (:class:`labd.replay.RerunResult`)."""

    overrides: list[str]
    records: np.ndarray

_DPI = 110
_SIZE = (10.0, 5.6)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _title(log: RunLog, what: str) -> str:
    md = log.run_metadata
    bits = [md.get("run_id", log.path.stem)]
    for key in ("controller", "backend"):
        v = md.get(key, "").strip('"')
        if v and v != "null":
            bits.append(v)
    rate = md.get("rate_hz")
    if rate:
        bits.append(f"{float(rate):g} Hz")
    return f"{what} — " + ", ".join(bits)


def write_run_plots(
    log: RunLog | str | Path, out_dir: str | Path, *, rerun: RerunResult | None = None
) -> list[Path]:
    """Write the run's PNG plots into ``out_dir`` (created); returns the paths written."""
    run = log if isinstance(log, RunLog) else open_log(log)
    ticks = run.ticks()
    if len(ticks) == 0:
        raise LogError(f"{run.path} holds no ticks: nothing to plot")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise LogError(f"cannot create the plot directory {out}: {err.strerror or err}") from err
    plt = _pyplot()
    t = (ticks["t_ns"] - ticks["t_ns"][0]) * 1e-9
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        p = out / name
        fig.tight_layout()
        try:
            fig.savefig(p, dpi=_DPI)
        except OSError as err:
            raise LogError(f"cannot write {p}: {err.strerror or err}") from err
        finally:
            plt.close(fig)
        paths.append(p)

    # --- cart ----------------------------------------------------------------------------------
    fig, (ax, ax_err) = plt.subplots(
        2, 1, figsize=_SIZE, sharex=True, gridspec_kw={"height_ratios": [3, 1.4]}
    )
    ax.plot(t, ticks["x_d_m"] * 1e3, color="0.35", lw=1.6, ls="--", label="desired $x_d$")
    ax.plot(t, ticks["x_m"] * 1e3, color="tab:blue", lw=1.1, label="measured $x$")
    if np.any(ticks["x_hat_m"] != ticks["x_m"]):
        ax.plot(t, ticks["x_hat_m"] * 1e3, color="tab:cyan", lw=0.8, alpha=0.8, label=r"observer $\hat x$")
    ax.set_ylabel("cart position [mm]")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    ax.set_title(_title(run, "Cart position"))
    err_mm = (ticks["x_m"] - ticks["x_d_m"]) * 1e3
    ax_err.plot(t, err_mm, color="tab:red", lw=0.9)
    rms = float(np.sqrt(np.mean(err_mm**2)))
    ax_err.axhline(0, color="0.5", lw=0.6)
    ax_err.set_ylabel("$x - x_d$ [mm]")
    ax_err.set_xlabel("time [s]")
    ax_err.grid(alpha=0.3)
    ax_err.set_title(
        f"tracking error: RMS {rms:.3g} mm, max |e| {np.max(np.abs(err_mm)):.3g} mm", fontsize=9, loc="left"
    )
    save(fig, "cart.png")

    # --- pendulum ---------------------------------------------------------------------------------
    fig, ax = plt.subplots(figsize=_SIZE)
    ax.plot(
        t, np.degrees(ticks["theta_d_rad"]), color="0.35", lw=1.6, ls="--", label=r"law's desired $\theta_d$"
    )
    ax.plot(t, np.degrees(ticks["theta_rad"]), color="tab:green", lw=1.1, label=r"measured $\theta$")
    if np.any(ticks["theta_hat_rad"] != ticks["theta_rad"]):
        ax.plot(
            t,
            np.degrees(ticks["theta_hat_rad"]),
            color="tab:olive",
            lw=0.8,
            alpha=0.8,
            label=r"observer $\hat\theta$",
        )
    ax.set_ylabel("pendulum angle from upright [deg]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    ax.set_title(_title(run, "Pendulum angle"))
    save(fig, "pendulum.png")

    # --- volts ------------------------------------------------------------------------------------
    fig, ax = plt.subplots(figsize=_SIZE)
    ax.plot(t, ticks["volts_law"], color="tab:purple", lw=0.9, label="control law")
    if np.any(ticks["volts_antistiction"] != 0):
        ax.plot(
            t, ticks["volts_antistiction"], color="tab:orange", lw=0.9, label="anti-stiction feed-forward"
        )
    ax.plot(t, ticks["volts_applied"], color="black", lw=0.8, alpha=0.75, label="applied (after clamp/slew)")
    if rerun is not None and rerun.overrides and len(rerun.records):
        tr = (rerun.records["t_ns"] - ticks["t_ns"][0]) * 1e-9
        ax.plot(
            tr,
            rerun.records["volts_cmd"],
            color="tab:red",
            lw=0.9,
            ls=":",
            label="rerun command with " + ", ".join(rerun.overrides),
        )
    sat = ticks["saturated"] != 0
    if sat.any():
        ax.plot(
            t[sat], ticks["volts_applied"][sat], "|", color="tab:red", ms=6, label="clamped / slew-limited"
        )
    ax.axhline(0, color="0.5", lw=0.6)
    ax.set_ylabel("volts [V]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    ax.set_title(_title(run, "Motor voltage"))
    save(fig, "volts.png")

    # --- sliding vector and the Lemma 2.1 bound ------------------------------------------------------
    fig, ax = plt.subplots(figsize=_SIZE)
    s_norm = np.asarray(ticks["s_norm"], dtype=float)
    bound = np.asarray(ticks["bound_b"], dtype=float)
    if np.any(s_norm > 0) or np.any(bound > 0):
        floor = _positive_floor(s_norm, bound)
        ax.semilogy(t, np.maximum(s_norm, floor), color="tab:blue", lw=0.9, label=r"$\|s\|$ (2.4)")
        if np.any(bound > 0):
            ax.semilogy(
                t,
                np.maximum(bound, floor),
                color="tab:red",
                lw=1.2,
                ls="--",
                label="ultimate bound $B$, Lemma 2.1 (2.53)",
            )
            inside = float(np.mean(s_norm <= bound)) * 100
            ax.text(
                0.01,
                0.04,
                f"‖s‖ ≤ B on {inside:.1f} % of ticks",
                transform=ax.transAxes,
                fontsize=9,
                bbox={"fc": "white", "alpha": 0.8, "lw": 0},
            )
        ax.legend(loc="best", fontsize=9)
    else:
        ax.text(
            0.5,
            0.5,
            "this controller does not compute the sliding vector s",
            ha="center",
            transform=ax.transAxes,
        )
    ax.set_ylabel(r"$\|s\|$ [SI]")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3, which="both")
    ax.set_title(_title(run, "Sliding vector and its ultimate bound"))
    save(fig, "sliding.png")

    # --- lateness -------------------------------------------------------------------------------------
    fig, ax = plt.subplots(figsize=_SIZE)
    late_us = ticks["lateness_ns"] * 1e-3
    period_us = 1e6 / run.rate_hz if run.rate_hz > 0 else 0.0
    if np.any(late_us != 0):
        hi = max(float(np.max(late_us)), period_us * 0.6)
        lo = min(0.0, float(np.min(late_us)))
        bins = np.linspace(lo, hi, 80)
        ax.hist(late_us, bins=bins, color="tab:blue", alpha=0.85, log=True)
        if period_us:
            ax.axvline(
                period_us / 2,
                color="tab:red",
                ls="--",
                lw=1.2,
                label=f"late: > half a period ({period_us / 2:.0f} µs)",
            )
        n_late = int(np.sum(late_us > period_us / 2)) if period_us else 0
        p50, p99 = np.percentile(late_us, [50, 99])
        ax.text(
            0.99,
            0.95,
            f"p50 {p50:.1f} µs, p99 {p99:.1f} µs, max {np.max(late_us):.1f} µs\n"
            f"{n_late} late ticks of {len(late_us)}",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize=9,
            bbox={"fc": "white", "alpha": 0.8, "lw": 0},
        )
        ax.legend(loc="center right", fontsize=9)
        ax.set_ylabel("ticks")
    else:
        ax.text(
            0.5,
            0.5,
            "no lateness recorded (simulated clock: ticks run back to back)",
            ha="center",
            transform=ax.transAxes,
        )
    ax.set_xlabel("lateness: wake-up time minus deadline [µs]")
    ax.grid(alpha=0.3)
    ax.set_title(_title(run, "Tick lateness"))
    save(fig, "lateness.png")
    return paths


def _positive_floor(*arrays: np.ndarray) -> float:
    pos = np.concatenate([a[a > 0] for a in arrays])
    return float(pos.min()) * 0.5 if len(pos) else 1e-12
