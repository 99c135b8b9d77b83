"""``labd tune-linear``: the DLA law's linearised closed loop (poles, damping, gains) for the config's
constants, and with ``--search`` the constants that put its slowest pole furthest left within the
``[tune_linear]`` constraints, written as a versioned parameter set (docs/tuning.md)."""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from pathlib import Path
from typing import Any

from labd.cli_common import add_config_args


def register(sub: Any) -> None:
    p = sub.add_parser(
        "tune-linear",
        help="the DLA law's linearised closed loop; --search tunes its constants and writes a parameter set",
        description=(
            "Linearise the configured rig's DLA closed loop (plant and law) about its operating point and "
            "print its poles, damping and gains; with --search, search Λ, K_Df, γ, α₁ (β unchanged) for the "
            "slowest pole furthest left with ζ ≥ min_damping and |gains| ≤ max_gains ([tune_linear])."
        ),
    )
    add_config_args(p)
    p.add_argument("--search", action="store_true", help="search the constants and write a parameter set")
    p.add_argument("--min-damping", type=float, metavar="ZETA", help="ζ every pole must have (0…1)")
    p.add_argument(
        "--max-gains",
        metavar="G,G,…",
        help="|∂u/∂(q, q̇)| bounds, positions then rates (the cart: V/m,V/rad,V/(m/s),V/(rad/s))",
    )
    p.add_argument("--iterations", type=int, metavar="N", help="differential-evolution generations")
    p.add_argument("--seed", type=int, metavar="N", help="search seed")
    p.add_argument("--name", metavar="NAME", help="name of the set (default: dla-v<NNN>, the next version)")
    p.add_argument("--params-dir", metavar="DIR", help="where the set goes (default: params.dir)")
    p.set_defaults(func=_tune_linear)


def _overrides(args: argparse.Namespace) -> list[str]:
    items = list(args.overrides)
    if args.min_damping is not None:
        items.append(f"tune_linear.min_damping={args.min_damping!r}")
    if args.max_gains is not None:
        items.append(f"tune_linear.max_gains=[{args.max_gains}]")
    if args.iterations is not None:
        items.append(f"tune_linear.iterations={args.iterations}")
    if args.seed is not None:
        items.append(f"tune_linear.seed={args.seed}")
    return items


def _tables(loop: Any, title: str) -> list[Any]:
    from rich.table import Table

    from controllers.linear_tuning import format_pole

    poles = Table(title=f"{title}: linearised closed-loop poles")
    for col in ("pole (1/s)", "ζ", "time constant (s)", "frequency (rad/s)"):
        poles.add_column(col, justify="right")
    shown: set[tuple[float, float]] = set()
    for p, z in zip(loop.poles_per_s, loop.damping, strict=True):
        key = (round(p.real, 9), round(abs(p.imag), 9))
        if key in shown:
            continue  # the conjugate of a pair already shown
        shown.add(key)
        tau = f"{-1.0 / p.real:.3g}" if p.real < 0 else "unstable"
        poles.add_row(format_pole(complex(p)), f"{z:.3f}", tau, f"{abs(p):.3g}")
    gains = Table(title=f"{title}: gains ∂u/∂(state) at the operating point")
    gains.add_column("input")
    for name in loop.gain_names:
        gains.add_column(f"∂u/∂{name}", justify="right")
    for i, row in enumerate(loop.gains):
        gains.add_row(str(i + 1), *(f"{g:.4g}" for g in row))
    return [poles, gains]


def _tune_linear(args: argparse.Namespace) -> int:
    from rich.console import Console

    from controllers.linear_tuning import check_stable, format_pole, linearise, search
    from labd import __version__
    from labd.assembly import rig_model
    from labd.config import load_config
    from labd.core.errors import ConfigError

    items = _overrides(args)
    try:
        cfg = load_config(args.config, items)
    except ConfigError:
        if not args.search:
            raise
        # an unstable start is still a start for the search: take the constants unchecked
        cfg = load_config(args.config, [*items, "controller.kind=lqr"])
    rig = rig_model(cfg)
    period_s = 1.0 / cfg.loop.rate_hz
    console = Console(width=120)
    loop = linearise(rig, cfg.controller.dla, period_s)
    label = cfg.controller.dla.constants_applied or "config"
    for t in _tables(loop, f"{cfg.rig.model}, {label} constants"):
        console.print(t)
    print(
        f"slowest pole {format_pole(loop.slowest)} 1/s, smallest ζ {loop.min_damping:.3f}, "
        f"(2.19) pivot ratio {loop.pivot_ratio:.3f}"
    )
    if not args.search:
        check_stable(rig, cfg.controller.dla, period_s)
        return 0
    tl = cfg.tune_linear
    print(
        f"searching Λ, K_Df, γ, α₁ (β = {cfg.controller.dla.beta:g} unchanged): ζ ≥ {tl.min_damping:g}, "
        f"|gains| ≤ {tl.max_gains}, {tl.iterations} generations …",
        flush=True,
    )
    result = search(rig, cfg.controller.dla, period_s, tl)
    for t in _tables(result.best, "searched constants"):
        console.print(t)
    best = result.best
    print(
        f"slowest pole {format_pole(best.slowest)} 1/s, smallest ζ {best.min_damping:.3f}, "
        f"(2.19) pivot ratio {best.pivot_ratio:.3f}"
    )
    if not result.feasible:
        print("labd: error: no constants met the constraints; no parameter set written", file=sys.stderr)
        return 1
    from labd.config.dla_sets import write_dla_set

    directory = Path(args.params_dir) if args.params_dir else Path(cfg.params.dir)
    path = write_dla_set(
        directory,
        dla=result.constants,
        loop=best,
        name=args.name,
        method=(
            f"labd tune-linear: differential evolution on the linearised closed loop, slowest pole "
            f"{format_pole(best.slowest)} 1/s"
        ),
        fit={
            "searched": list(result.searched),
            "evaluations": result.evaluations,
            "start_slowest_re_per_s": float(result.start.poles_per_s[0].real),
            "min_damping": tl.min_damping,
            "min_pivot_ratio": tl.min_pivot_ratio,
            "pivot_ratio": best.pivot_ratio,
            "max_gains": list(tl.max_gains),
            "gain_units": "input units per state unit (the cart: V/m, V/rad, V/(m/s), V/(rad/s))",
        },
        provenance={
            "rig": cfg.rig.model,
            "plant_source": cfg.rig.plant.source if hasattr(cfg.rig.plant, "source") else "",
            "rate_hz": cfg.loop.rate_hz,
            "start_constants": cfg.controller.dla.constants_applied or "config",
            "search_box": {
                "lambda_range_per_s": list(tl.lambda_range_per_s),
                "gamma_range_per_s": list(tl.gamma_range_per_s),
                "alpha1_range": list(tl.alpha1_range),
                "kdf_factor": tl.kdf_factor,
                "integral_range_per_s": list(tl.integral_range_per_s),
            },
            "iterations": tl.iterations,
            "population": tl.population,
            "seed": tl.seed,
            "optimizer": "scipy.optimize.differential_evolution (penalty: infeasible above feasible)",
            "date_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "labd_version": __version__,
        },
    )
    print(f"parameter set: {path}")
    print(f"use it: --set controller.dla.constants={path.stem}")
    return 0
