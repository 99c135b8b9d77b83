"""From logs to a parameter set: fit, write the set with its provenance, draw the plots.

The one place the CLI (``labd sysid step|friction|fit``) and the daemon's post-run hook share: a fit
that fails raises FitError and writes nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labd.core.errors import FitError
from sysid.data import FRICTION_KIND, STEP_KIND, ConfigReader, OnBlocksData
from sysid.fit import StepFitResult, fit_steps
from sysid.friction import FrictionFit, fit_friction
from sysid.paramsets import write_set
from sysid.report import plot_friction, plot_steps


@dataclass(frozen=True)
class Identification:
    """What one identification produced."""

    kind: str  # sysid_step | friction_ramp
    summary: dict[str, Any]
    parameter_set: Path | None
    plots: list[Path] = field(default_factory=list)
    step_fit: StepFitResult | None = None
    friction_fit: FrictionFit | None = None


def load_runs(paths: Sequence[str | Path], read_config: ConfigReader) -> list[OnBlocksData]:
    if not paths:
        raise FitError("no logs given")
    return [OnBlocksData.from_log(p, read_config) for p in paths]


def _provenance(runs: Sequence[OnBlocksData]) -> dict[str, Any]:
    first = runs[0]
    return {
        "runs": [r.run_id for r in runs],
        "logs": [r.log_path for r in runs if r.log_path],
        "backend": str(first.metadata.get("backend") or first.config.backend),
        "run_kinds": sorted({r.kind for r in runs if r.kind}),
        "run_config_sets": {
            "rig": first.config.params.rig_applied,
            "sim": first.config.params.sim_applied,
        },
        "config": first.config.to_toml_dict(),
    }


def _inherited_static(
    runs: Sequence[OnBlocksData], coulomb_pos: float | None, coulomb_neg: float | None
) -> tuple[dict[str, float], list[str]]:
    """Step tests do not see breakaway: carry the run config's levels, never below the new Coulomb ones."""
    anti = runs[0].config.antistiction
    out: dict[str, float] = {}
    notes: list[str] = []
    for key, coulomb, static in (
        ("pos", coulomb_pos, anti.static_pos_n),
        ("neg", coulomb_neg, anti.static_neg_n),
    ):
        if coulomb is None:
            continue
        out[f"coulomb_{key}_n"] = coulomb
        out[f"static_{key}_n"] = max(static, coulomb)
        notes.append(
            f"static_{key}_n carried from the run's config antistiction.static_{key}_n = {static:g} N "
            + ("" if static >= coulomb else f"(raised to the fitted Coulomb level {coulomb:.4g} N) ")
            + "(steps do not measure breakaway; run `labd sysid friction`)"
        )
    return out, notes


def identify_drive(
    runs: Sequence[OnBlocksData],
    *,
    params_dir: Path | None,
    plots_dir: Path | None = None,
    name: str | None = None,
) -> Identification:
    """Both fits of the step runs; a parameter set in ``params_dir`` (None: write none) and plots."""
    result = fit_steps(runs)
    summary = result.summary()
    j = result.joint
    set_path: Path | None = None
    if params_dir is not None:
        friction, notes = _inherited_static(runs, j.coulomb_pos_n, j.coulomb_neg_n)
        fit = {
            "method": "joint",
            "interval_level": 0.95,
            "intervals": {k: list(v) for k, v in j.ci95.items()},
            "residual_rms_m": j.residual_rms_m,
            "residual_max_m": j.residual_max_m,
            "n_samples": j.n_samples,
            "thesis_a2_kg": result.thesis.a2_kg,
            "thesis_a3_ns_per_m": result.thesis.a3_ns_per_m,
            "steps": summary["steps"],
        }
        set_path = write_set(
            params_dir,
            kind="drive",
            name=name,
            method=(
                "joint fit of encoder positions of all steps on blocks to A2·ẍ + A3·ẋ + F_c·sign(ẋ) = A4·V "
                "(exact zero-order-hold integration, scipy least_squares); thesis two-stage method "
                "((5.27) steady state, (5.28) least squares) reported alongside"
            ),
            plant={"a2_kg": j.a2_kg, "a3_ns_per_m": j.a3_ns_per_m, "a4_n_per_v": j.a4_n_per_v},
            friction=friction,
            fit=fit,
            provenance=_provenance(runs),
            notes=[
                "a4_n_per_v is the config's rig.plant.a4_n_per_v: steps identify A4/A3 and A4/A2 only",
                *notes,
            ],
        )
    summary["parameter_set"] = str(set_path) if set_path else None
    plots: list[Path] = []
    if plots_dir is not None:
        plots = plot_steps(result, plots_dir)
        summary["plots"] = [str(p) for p in plots]
    return Identification(STEP_KIND, summary, set_path, plots, step_fit=result)


def identify_friction(
    runs: Sequence[OnBlocksData],
    *,
    params_dir: Path | None,
    plots_dir: Path | None = None,
    name: str | None = None,
) -> Identification:
    """Breakaway and sliding levels per direction; a set the antistiction section can use, and plots."""
    fit = fit_friction(runs)
    summary = fit.summary()
    set_path: Path | None = None
    if params_dir is not None:
        friction = {
            k: v
            for k, v in (
                ("coulomb_pos_n", fit.coulomb_pos_n),
                ("coulomb_neg_n", fit.coulomb_neg_n),
                ("static_pos_n", fit.static_pos_n),
                ("static_neg_n", fit.static_neg_n),
            )
            if v is not None
        }
        plant = runs[0].config.rig.plant
        set_path = write_set(
            params_dir,
            kind="friction",
            name=name,
            method=(
                "slow ramps on blocks: breakaway = A4·V when the cart left rest (onset extrapolated from "
                "its first counts); sliding = Coulomb level of a position fit after breakaway"
            ),
            plant={"a2_kg": plant.a2_kg, "a3_ns_per_m": plant.a3_ns_per_m, "a4_n_per_v": plant.a4_n_per_v},
            friction=friction,
            fit={
                "interval_level": 0.95,
                "intervals": {k: list(v) for k, v in fit.ci95.items()},
                "residual_rms_m": fit.residual_rms_m,
                "fitted_a2_kg": fit.a2_kg,
                "fitted_a3_ns_per_m": fit.a3_ns_per_m,
                "ramps": summary["ramps"],
            },
            provenance=_provenance(runs),
            notes=[
                f"[plant] is carried from the run's config (rig.plant: {plant.source}); the ramp fit's own "
                f"A2, A3 are in [fit]",
            ],
        )
    summary["parameter_set"] = str(set_path) if set_path else None
    plots: list[Path] = []
    if plots_dir is not None:
        plots = plot_friction(fit, plots_dir)
        summary["plots"] = [str(p) for p in plots]
    return Identification(FRICTION_KIND, summary, set_path, plots, friction_fit=fit)


def identify_logs(
    paths: Sequence[str | Path],
    *,
    read_config: ConfigReader,
    params_dir: Path | None,
    plots_dir: Path | None = None,
    name: str | None = None,
) -> Identification:
    """Refit existing logs (all step tests, or all friction tests) without moving anything.

    ``read_config`` validates each log's recorded config (the application's ``validate_config``).
    """
    runs = load_runs(paths, read_config)
    kinds = {r.kind or STEP_KIND for r in runs}
    if kinds == {FRICTION_KIND}:
        return identify_friction(runs, params_dir=params_dir, plots_dir=plots_dir, name=name)
    bad = [r for r in runs if r.kind and r.kind != STEP_KIND]
    if bad:
        raise FitError(
            f"{bad[0].label}: run kind {bad[0].kind!r} is not a step test ({STEP_KIND!r}) "
            f"or friction test ({FRICTION_KIND!r})"
        )
    return identify_drive(runs, params_dir=params_dir, plots_dir=plots_dir, name=name)
