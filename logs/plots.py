"""Run plots (PNG, matplotlib Agg): what a lab user looks at after a run.

``write_run_plots(log, out_dir)`` writes, from the log's own schema (so for any rig)

- one plot per axis, named after its sensor (the cart's ``cart.png`` and ``pendulum.png``): measured,
  observer estimate and desired history; the tracking error below for the tracked axes;
- one plot per input (the cart's ``volts.png``): the law's command, the anti-stiction feed-forward,
  what was applied and, when the disturbance observer ran, its estimate d̂ (``disturbance_v``);
- ``contact.png`` — a log with a contact point (the rolling wheel): the X-Y path, desired (4.6)–(4.7)
  against the simulator's contact point (4.2)–(4.3) or the law's odometry, the path error below, the
  disturbance windows shaded;
- ``sliding.png`` — ‖s‖ beside the Lemma 2.1 ultimate bound B (2.53), log scale;
- ``lateness.png`` — histogram of tick lateness, with the half-period "late" threshold.

``rerun=`` (a :class:`labd.replay.RerunResult` with overrides, or anything with ``overrides`` and
``records``) adds the recomputed command to the volts plot.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from labd.core.errors import LogError
from labd.core.safefiles import create_in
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


class _PlotDir:
    """A directory (created) that PNGs are saved into; a disk error is a LogError naming the path.

    Given ``dir_fd`` (a folder the caller opened, e.g. ``labd.core.safefiles.own_dir``), each PNG is created
    in that very folder without following a link named like it; else in ``out_dir`` as named.
    """

    def __init__(self, out_dir: str | Path, dir_fd: int | None = None) -> None:
        self.out = Path(out_dir)
        self.dir_fd = dir_fd
        if dir_fd is None:
            try:
                self.out.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                raise LogError(f"cannot create the plot directory {self.out}: {err.strerror or err}") from err
        self.plt = _pyplot()
        self.paths: list[Path] = []

    def save(self, fig: Any, name: str) -> None:
        """Write ``fig`` as ``name`` and close it."""
        path = self.out / name
        fig.tight_layout()
        try:
            if self.dir_fd is None:
                fig.savefig(path, dpi=_DPI)
            else:
                with os.fdopen(create_in(self.dir_fd, name), "wb") as f:
                    fig.savefig(f, dpi=_DPI, format="png")
        except OSError as err:
            raise LogError(f"cannot write {path}: {err.strerror or err}") from err
        finally:
            self.plt.close(fig)
        self.paths.append(path)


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
    log: RunLog | str | Path,
    out_dir: str | Path,
    *,
    rerun: RerunResult | None = None,
    dir_fd: int | None = None,
) -> list[Path]:
    """Write the run's PNG plots into ``out_dir`` (created; or the folder ``dir_fd`` opened, named
    ``out_dir`` in messages); returns the paths written."""
    run = log if isinstance(log, RunLog) else open_log(log)
    ticks = run.ticks()
    if len(ticks) == 0:
        raise LogError(f"{run.path} holds no ticks: nothing to plot")
    pngs = _PlotDir(out_dir, dir_fd)
    plt, save = pngs.plt, pngs.save
    t = (ticks["t_ns"] - ticks["t_ns"][0]) * 1e-9

    schema = run.schema
    tracked = _tracked_axes(run, schema)
    for i, _axis in enumerate(schema.axes):
        save(_axis_figure(plt, run, ticks, t, schema, i, tracked), f"{_axis_stem(schema, i)}.png")
    for stem in schema.inputs:
        save(_input_figure(plt, run, ticks, t, stem, rerun), f"{stem}.png")
    if contact_fields(schema.names) is not None:
        save(_contact_figure(plt, run, ticks, t), "contact.png")

    # --- sliding vector and the Lemma 2.1 bound ------------------------------------------------------
    fig, ax = plt.subplots(figsize=_SIZE)
    # a law that does not declare the DLA's fields has no s_norm column (an older log has zeros)
    has_s = "s_norm" in schema.names and "bound_b" in schema.names
    s_norm = np.asarray(ticks["s_norm"] if has_s else np.zeros(len(ticks)), dtype=float)
    bound = np.asarray(ticks["bound_b"] if has_s else np.zeros(len(ticks)), dtype=float)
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
    return pngs.paths


def contact_fields(names: Any) -> tuple[str, str, str, str] | None:
    """(x, y, x_d, y_d) field names of a log's contact point: the simulator's, else the odometry's."""
    if "contact_x_d_m" not in names:
        return None
    stem = "contact_{}_m" if "contact_x_m" in names else "contact_{}_hat_m"
    return stem.format("x"), stem.format("y"), "contact_x_d_m", "contact_y_d_m"


def contact_error_m(ticks: np.ndarray) -> np.ndarray:
    """‖(x, y) − (x_d, y_d)‖ per tick (metres)."""
    names = contact_fields(ticks.dtype.names or ())
    if names is None:
        raise LogError("the log has no contact point (contact_x_d_m): not a rolling-wheel run")
    x, y, xd, yd = names
    return np.asarray(np.hypot(ticks[x] - ticks[xd], ticks[y] - ticks[yd]), dtype=float)


def disturbance_windows(ticks: np.ndarray, t: np.ndarray) -> list[tuple[float, float, str]]:
    """(start s, end s, axis field) of each logged disturbance's non-zero stretch."""
    out: list[tuple[float, float, str]] = []
    for name in ticks.dtype.names or ():
        if "_disturbance_" not in name:
            continue
        on = np.asarray(ticks[name] != 0, dtype=np.int8)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], on, [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            end = t[b] if b < len(t) else t[-1]
            out.append((float(t[a]), float(end), name))
    return out


def fallback_windows(ticks: np.ndarray, t: np.ndarray) -> list[tuple[float, float]]:
    """(start s, end s) of each stretch the runtime-assurance supervisor's fallback drove the rig."""
    if "supervisor_mode" not in (ticks.dtype.names or ()):
        return []
    on = np.asarray(ticks["supervisor_mode"] != 0, dtype=np.int8)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on, [0]])))
    return [
        (float(t[a]), float(t[b] if b < len(t) else t[-1]))
        for a, b in zip(edges[::2], edges[1::2], strict=True)
    ]


def _shade_fallback(ax: Any, windows: list[tuple[float, float]]) -> None:
    for k, (a, b) in enumerate(windows):
        label = "supervisor: fallback drives" if not k else None
        ax.axvspan(a, b, color="tab:red", alpha=0.12, lw=0, label=label)


def _contact_axes(plt: Any) -> tuple[Any, Any, Any]:
    """A contact-point figure: the X-Y path on equal axes (left), the path error against time."""
    fig, (ax, ax_err) = plt.subplots(1, 2, figsize=(12.0, 5.6), gridspec_kw={"width_ratios": [1.3, 1]})
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    return fig, ax, ax_err


def _contact_figure(plt: Any, run: RunLog, ticks: np.ndarray, t: np.ndarray) -> Any:
    names = contact_fields(ticks.dtype.names or ())
    assert names is not None
    x, y, xd, yd = names
    source = "simulator" if x == "contact_x_m" else "odometry"
    fig, ax, ax_err = _contact_axes(plt)
    ax.plot(ticks[xd], ticks[yd], color="0.35", lw=1.6, ls="--", label="desired $(x_d, y_d)$ (4.6)–(4.7)")
    ax.plot(ticks[x], ticks[y], color="tab:blue", lw=1.1, label=f"contact point $(x, y)$ ({source})")
    ax.plot(ticks[x][:1], ticks[y][:1], "o", color="tab:blue", ms=4)
    ax.legend(loc="best", fontsize=9)
    ax.set_title(_title(run, "Contact point"))
    err = contact_error_m(ticks)
    ax_err.plot(t, err * 1e3, color="tab:red", lw=0.9)
    for a, b, _name in disturbance_windows(ticks, t):
        ax_err.axvspan(a, b, color="tab:orange", alpha=0.25, lw=0)
    ax_err.set_xlabel("time [s]")
    ax_err.set_ylabel(r"path error $\|(x, y) - (x_d, y_d)\|$ [mm]")
    ax_err.grid(alpha=0.3)
    ax_err.set_title(
        f"max {err.max() * 1e3:.3g} mm, RMS {np.sqrt(np.mean(err**2)) * 1e3:.3g} mm (shaded: disturbance)",
        fontsize=9,
        loc="left",
    )
    return fig


def write_compare_plots(
    logs: Sequence[RunLog | str | Path], out_dir: str | Path, labels: Sequence[str] | None = None
) -> list[Path]:
    """Overlay several runs of one rig: each axis's tracking error against time, and for a rig with a
    contact point its X-Y paths and path errors (``compare-<axis>.png``, ``compare-contact.png``)."""
    runs = [log if isinstance(log, RunLog) else open_log(log) for log in logs]
    if len(runs) < 2:
        raise LogError("compare needs at least two logs")
    names = list(labels) if labels else [r.path.stem for r in runs]
    if len(names) != len(runs):
        raise LogError(f"compare: {len(names)} labels for {len(runs)} logs")
    rigs = {r.rig for r in runs}
    if len(rigs) > 1:
        raise LogError(f"compare: the logs are of different rigs ({', '.join(sorted(rigs))})")
    data = [r.ticks() for r in runs]
    for r, d in zip(runs, data, strict=True):
        if len(d) == 0:
            raise LogError(f"{r.path} holds no ticks: nothing to compare")
    pngs = _PlotDir(out_dir)
    plt, save = pngs.plt, pngs.save
    times = [(d["t_ns"] - d["t_ns"][0]) * 1e-9 for d in data]

    schema = runs[0].schema
    n = len(schema.axes)
    cf = schema.control_fields
    for i in range(n):
        pos, des = cf[i], cf[3 * n + 3 * i]
        linear = pos.endswith("_m")
        scale, unit = (1e3, "mm") if linear else (1.0, "rad")
        fig, ax = plt.subplots(figsize=_SIZE)
        for d, t, label in zip(data, times, names, strict=True):
            ax.plot(t, (d[pos] - d[des]) * scale, lw=1.0, label=label)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{pos.rsplit('_', 1)[0]} error [{unit}]")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=9)
        ax.set_title(f"{_axis_stem(schema, i)}: measured minus desired")
        save(fig, f"compare-{_axis_stem(schema, i)}.png")
    if all(contact_fields(d.dtype.names or ()) is not None for d in data):
        fig, ax, ax_err = _contact_axes(plt)
        xd, yd = "contact_x_d_m", "contact_y_d_m"
        ax.plot(data[0][xd], data[0][yd], color="0.35", lw=1.6, ls="--", label="desired $(x_d, y_d)$")
        for d, t, label in zip(data, times, names, strict=True):
            fx, fy, _, _ = contact_fields(d.dtype.names or ()) or ("", "", "", "")
            ax.plot(d[fx], d[fy], lw=1.0, label=label)
            ax_err.semilogy(t, np.maximum(contact_error_m(d), 1e-6), lw=1.0, label=label)
        ax.legend(loc="best", fontsize=9)
        ax.set_title("Contact point: X-Y path")
        windows = {w[:2] for d, t in zip(data, times, strict=True) for w in disturbance_windows(d, t)}
        for a, b in sorted(windows):
            ax_err.axvspan(a, b, color="tab:orange", alpha=0.2, lw=0)
        ax_err.set_xlabel("time [s]")
        ax_err.set_ylabel("path error [m]")
        ax_err.grid(alpha=0.3, which="both")
        ax_err.legend(loc="best", fontsize=9)
        ax_err.set_title("path error (shaded: the disturbances)", fontsize=9, loc="left")
        save(fig, "compare-contact.png")
    return pngs.paths


def _positive_floor(*arrays: np.ndarray) -> float:
    pos = np.concatenate([a[a > 0] for a in arrays])
    return float(pos.min()) * 0.5 if len(pos) else 1e-12


def _axis_stem(schema: Any, i: int) -> str:
    """The plot's name: the sensor on the axis (the cart's ``cart``, ``pendulum``), else the axis."""
    if i < len(schema.counts):
        return str(schema.counts[i]).removesuffix("_counts")
    return str(schema.axes[i]).rsplit("_", 1)[0]


def _tracked_axes(run: RunLog, schema: Any) -> set[str]:
    """Axes whose error is the run's tracking error (the summary says; before rig models: the cart's x)."""
    names = run.summary.get("tracking_axes") or [str(schema.axes[0]).rsplit("_", 1)[0]]
    return {str(a) for a in names}


def _axis_figure(
    plt: Any, run: RunLog, ticks: np.ndarray, t: np.ndarray, schema: Any, i: int, tracked: set[str]
) -> Any:
    """One axis: measured, observer estimate and desired history; its tracking error when it is tracked."""
    n = len(schema.axes)
    cf = schema.control_fields
    pos, est, des = cf[i], cf[n + 2 * i], cf[3 * n + 3 * i]
    axis = pos.rsplit("_", 1)[0]
    linear = pos.endswith("_m")
    scale, unit = (1e3, "mm") if linear else (180.0 / np.pi, "deg")
    stem = _axis_stem(schema, i)
    what = "position" if linear else "angle"
    sym = {"theta": r"\theta", "phi": r"\phi", "psi": r"\psi"}.get(axis, axis)
    is_tracked = axis in tracked
    if is_tracked:
        fig, (ax, ax_err) = plt.subplots(
            2, 1, figsize=_SIZE, sharex=True, gridspec_kw={"height_ratios": [3, 1.4]}
        )
    else:
        fig, ax = plt.subplots(figsize=_SIZE)
    ax.plot(t, ticks[des] * scale, color="0.35", lw=1.6, ls="--", label=f"desired ${sym}_d$")
    ax.plot(
        t, ticks[pos] * scale, color="tab:blue" if linear else "tab:green", lw=1.1, label=f"measured ${sym}$"
    )
    if np.any(ticks[est] != ticks[pos]):
        ax.plot(
            t,
            ticks[est] * scale,
            color="tab:cyan" if linear else "tab:olive",
            lw=0.8,
            alpha=0.8,
            label=rf"observer $\hat{{{sym}}}$",
        )
    _shade_fallback(ax, fallback_windows(ticks, t))
    ax.set_ylabel(f"{stem} {what} [{unit}]")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    ax.set_title(_title(run, f"{stem.capitalize()} {what}"))
    if is_tracked:
        err = (ticks[pos] - ticks[des]) * scale
        ax_err.plot(t, err, color="tab:red", lw=0.9)
        rms = float(np.sqrt(np.mean(err**2)))
        ax_err.axhline(0, color="0.5", lw=0.6)
        ax_err.set_ylabel(f"${sym} - {sym}_d$ [{unit}]")
        ax_err.set_xlabel("time [s]")
        ax_err.grid(alpha=0.3)
        ax_err.set_title(
            f"tracking error: RMS {rms:.3g} {unit}, max |e| {np.max(np.abs(err)):.3g} {unit}",
            fontsize=9,
            loc="left",
        )
    else:
        ax.set_xlabel("time [s]")
    return fig


def _disturbance_field(run: RunLog, stem: str) -> str | None:
    """The disturbance observer's estimate for input ``stem`` (rigs/schema.py names), if it was logged."""
    names = run.schema.control_fields
    mine = [n for n in names if n == f"disturbance_{stem}"]
    if not mine and len(run.schema.inputs) == 1:
        mine = [n for n in names if n.startswith("disturbance_")]
    return mine[0] if mine else None


_INPUT_UNITS = {"volts": ("Motor voltage", "V"), "force_n": ("Force", "N")}


def _input_figure(
    plt: Any, run: RunLog, ticks: np.ndarray, t: np.ndarray, stem: str, rerun: RerunResult | None
) -> Any:
    """One input: the law's command, the anti-stiction feed-forward, what was applied, a rerun's command."""
    title, unit = _INPUT_UNITS.get(stem, (f"Command {stem}", "N·m" if stem.endswith("_nm") else stem))
    fig, ax = plt.subplots(figsize=_SIZE)
    ax.plot(t, ticks[f"{stem}_law"], color="tab:purple", lw=0.9, label="control law")
    if np.any(ticks[f"{stem}_antistiction"] != 0):
        ax.plot(
            t, ticks[f"{stem}_antistiction"], color="tab:orange", lw=0.9, label="anti-stiction feed-forward"
        )
    dist = _disturbance_field(run, stem)
    if dist is not None:
        ax.plot(t, ticks[dist], color="tab:green", lw=0.9, label=f"disturbance estimate $\\hat d$ ({dist})")
    applied = ticks[f"{stem}_applied"]
    ax.plot(t, applied, color="black", lw=0.8, alpha=0.75, label="applied (after clamp/slew)")
    if rerun is not None and rerun.overrides and len(rerun.records):
        tr = (rerun.records["t_ns"] - ticks["t_ns"][0]) * 1e-9
        ax.plot(
            tr,
            rerun.records[f"{stem}_cmd"],
            color="tab:red",
            lw=0.9,
            ls=":",
            label="rerun command with " + ", ".join(rerun.overrides),
        )
    sat = ticks["saturated"] != 0
    if sat.any():
        ax.plot(t[sat], applied[sat], "|", color="tab:red", ms=6, label="clamped / slew-limited")
    if f"candidate_{stem}" in (ticks.dtype.names or ()):
        ax.plot(t, ticks[f"candidate_{stem}"], color="tab:gray", lw=0.7, alpha=0.8, label="plugin's answer")
    _shade_fallback(ax, fallback_windows(ticks, t))
    ax.axhline(0, color="0.5", lw=0.6)
    ax.set_ylabel(f"{stem} [{unit}]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    ax.set_title(_title(run, title))
    return fig
