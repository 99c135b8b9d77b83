"""Logs out of MCAP: every /tick field as CSV."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from labd.core.errors import LogError


def write_csv(ticks: np.ndarray, path: str | Path) -> Path:
    """Every /tick field as CSV: one header row of field names, exact (round-trip) numbers."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            names = ticks.dtype.names or ()  # the log's own schema
            w.writerow(names)
            cols = []
            for name in names:
                col = ticks[name]
                cols.append(col.tolist() if col.dtype.kind == "i" else [repr(v) for v in col.tolist()])
            w.writerows(zip(*cols, strict=True))
    except OSError as err:
        raise LogError(f"cannot write {p}: {err.strerror or err}") from err
    return p
