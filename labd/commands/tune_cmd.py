"""``labd tune SPEC.toml``: search the controller constants over scenarios; write the winner as a
parameter set of kind ``controller`` and compare it with the baselines on held-out scenarios."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "tune",
        help="search the controller constants (Optuna TPE over simulated runs) and write a parameter set",
        description="Tune the constants in a study spec's [tune.space] over its [scenarios].",
    )
    p.add_argument("spec", metavar="SPEC.toml", help="the tuning study spec (docs/sweeps.md)")
    p.add_argument("--out", metavar="DIR", required=True, help="study directory (must be new)")
    p.add_argument(
        "--address", metavar="HOST:PORT", help="an existing Dask scheduler (default: a local cluster)"
    )
    p.add_argument("--workers", type=int, metavar="N", help="local cluster workers (default: the spec's)")
    p.add_argument("--params-dir", metavar="DIR", help="where the parameter set goes (default: params.dir)")
    p.set_defaults(func=_tune)


def _tune(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from labd.core.errors import ConfigError
    from labd.studies.tune import run_tune

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers: {args.workers} is not >= 1 (worker processes)")
    result = run_tune(
        args.spec,
        Path(args.out),
        address=args.address,
        workers=args.workers,
        progress=sys.stderr.isatty(),
        params_dir=Path(args.params_dir) if args.params_dir else None,
    )
    n_ok = sum(c.feasible for c in result.candidates)
    print(
        f"{len(result.candidates)} candidates, {n_ok} without a failure: {result.out_dir / 'candidates.csv'}"
    )
    if result.best is not None:
        print(f"best: candidate {result.best.number}, score {result.best.score:.6g}")
        for key, value in result.best.values.items():
            print(f"  {key} = {value:.6g}" if isinstance(value, float) else f"  {key} = {value}")
    if result.report:
        table = Table(title="held-out scenarios")
        for col in result.report[0]:
            table.add_column(col)
        for row in result.report:
            table.add_row(*(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row.values()))
        Console(width=120).print(table)
    if result.parameter_set is not None:
        print(f"parameter set: {result.parameter_set}")
        print(f"use it: labd params use {result.parameter_set.stem}")
    if result.interrupted:
        print("labd: interrupted: no parameter set written", file=sys.stderr)
        return 130
    if result.best is None:
        print(
            "labd: error: no candidate ran every scenario without a failure; no parameter set written",
            file=sys.stderr,
        )
        return 1
    return 0
