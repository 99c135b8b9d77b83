"""The results table: one row per trial (``trial``, the varied keys, the metrics, ``status``, ``fault``,
``log``, ``wall_s``, ``worker``) as CSV, and as Parquet beside it when pyarrow is installed.

Rows are appended to ``results.csv`` as trials finish (a study stopped half-way keeps what it did);
the finished table is rewritten in trial order.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

RESULTS_CSV = "results.csv"
RESULTS_PARQUET = "results.parquet"
TAIL_COLUMNS = ("status", "fault", "log", "wall_s", "worker")


def columns(varied: Sequence[str], metrics: Sequence[str]) -> list[str]:
    return ["trial", *varied, *metrics, *TAIL_COLUMNS]


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    return str(v)


class ResultsWriter:
    """Appends rows to ``results.csv`` (header first if the file is new), flushed row by row."""

    def __init__(self, path: Path, cols: Sequence[str]) -> None:
        self.path = path
        self.cols = list(cols)
        new = not path.exists() or path.stat().st_size == 0
        self._fh = path.open("a", newline="", encoding="utf-8")
        self._w = csv.writer(self._fh)
        if new:
            self._w.writerow(self.cols)
            self._fh.flush()

    def add(self, row: Mapping[str, Any]) -> None:
        self._w.writerow([_cell(row.get(c)) for c in self.cols])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def parse_cell(text: str) -> Any:
    if text == "":
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a results CSV, numbers parsed; a torn last line (a killed study) is dropped."""
    if not path.exists():
        return []
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            return []
        rows = [
            dict(zip(header, (parse_cell(c) for c in line), strict=True))
            for line in reader
            if len(line) == len(header)
        ]
    return rows


def write_table(directory: Path, rows: Iterable[Mapping[str, Any]], cols: Sequence[str]) -> list[Path]:
    """Rewrite ``results.csv`` in trial order (and ``results.parquet`` if pyarrow is there)."""
    ordered = sorted(rows, key=lambda r: int(r["trial"]))
    csv_path = directory / RESULTS_CSV
    tmp = csv_path.with_suffix(".tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for row in ordered:
            w.writerow([_cell(row.get(c)) for c in cols])
    tmp.replace(csv_path)
    written = [csv_path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    data = {c: [_parquet_cell(r.get(c)) for r in ordered] for c in cols}
    pq.write_table(pa.table(data), directory / RESULTS_PARQUET)
    written.append(directory / RESULTS_PARQUET)
    return written


def _parquet_cell(v: Any) -> Any:
    return v if v is None or isinstance(v, (int, float)) else str(v)
