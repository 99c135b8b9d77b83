"""``labd sweep SPEC.toml``: a study of simulated runs on a local or existing Dask cluster."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a study: every trial a simulated trajectory run, on a local or existing cluster",
        description="Run the trials of a study spec (TOML) and write results.csv, logs and plots.",
    )
    p.add_argument("spec", metavar="SPEC.toml", help="the study spec (docs/sweeps.md)")
    p.add_argument(
        "--out", metavar="DIR", required=True, help="study directory (must be new unless --resume)"
    )
    p.add_argument(
        "--resume", action="store_true", help="continue the study in DIR: run only unfinished trials"
    )
    p.add_argument(
        "--address", metavar="HOST:PORT", help="an existing Dask scheduler (default: a local cluster)"
    )
    p.add_argument("--workers", type=int, metavar="N", help="local cluster workers (default: the spec's)")
    p.add_argument("--no-plots", action="store_true", help="write the table only")
    p.set_defaults(func=_sweep)


def _sweep(args: argparse.Namespace) -> int:
    from labd.core.errors import ConfigError
    from labd.studies.sweep import run_sweep

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers: {args.workers} is not >= 1 (worker processes)")
    result = run_sweep(
        args.spec,
        Path(args.out),
        resume=args.resume,
        address=args.address,
        workers=args.workers,
        progress=sys.stderr.isatty(),
        plots=not args.no_plots,
    )
    done = len(result.rows)
    print(
        f"{done} of {result.total} trials in the table ({result.ran} run now, {result.failed} failed): "
        f"{result.tables[0]}"
    )
    for path in result.tables[1:]:
        print(f"table: {path}")
    if result.plots:
        print(f"plots: {result.plots[0].parent} ({len(result.plots)} PNG)")
    if result.interrupted:
        print(
            f"labd: interrupted: resume with `labd sweep {args.spec} --out {args.out} --resume`",
            file=sys.stderr,
        )
        return 130
    return 0
