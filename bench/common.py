"""The row type and table printer shared by the benchmark modules."""

from __future__ import annotations

from dataclasses import dataclass

from rich.console import Console
from rich.table import Table


@dataclass(frozen=True)
class Row:
    area: str
    figure: str
    value: str
    target: str = ""
    note: str = ""


def print_table(rows: list[Row]) -> None:
    table = Table(title="labd benchmarks")
    for col in ("area", "figure", "value", "target", "note"):
        table.add_column(col, justify="right" if col == "value" else "left")
    for r in rows:
        table.add_row(r.area, r.figure, r.value, r.target, r.note)
    Console(width=160).print(table)
