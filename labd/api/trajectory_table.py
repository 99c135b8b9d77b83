"""Trajectory tables over the API: uploaded rows checked as data, or a table named in ``api.trajectory_dir``.

A run request never names a path. ``trajectory.table = "NAME"`` means the file ``NAME.csv`` in the
directory the daemon's own config names (``api.trajectory_dir``); NAME is letters, digits, ``_`` and
``-`` only, the file must be a regular file (not a FIFO, device or symlink) no larger than the table
limit allows, and it is read here, in the API process, into rows that reach the loop as data
(``trajectory.points``). Errors name the table and the row, never the file's contents.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
import stat
from pathlib import Path

from labd.core.errors import ConfigError

#: what a table name may be: no separators, no dots, so it can only name a file in the directory
TABLE_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
#: bytes a row of a table file may take on average (generous: "123.456789,-0.123456789\r\n" is 25)
BYTES_PER_ROW = 64


def check_rows(rows: list[list[float]], max_rows: int, *, field: str = "trajectory.points") -> None:
    """At most ``max_rows`` rows (``api.max_trajectory_points``); the config checks the rest."""
    if len(rows) > max_rows:
        raise ConfigError(f"{field}: {len(rows)} rows is more than api.max_trajectory_points = {max_rows}")


def read_named_table(directory: Path, name: str, max_rows: int) -> list[list[float]]:
    """The rows (t_s, x_m) of ``directory/NAME.csv``; ConfigError naming ``trajectory.table`` otherwise."""
    where = f"trajectory.table: {name!r}" if TABLE_NAME.fullmatch(name) else "trajectory.table"
    if not TABLE_NAME.fullmatch(name):
        raise ConfigError(f"{where}: a table name is 1 to 64 letters, digits, '_' or '-'")
    limit = max_rows * BYTES_PER_ROW
    path = directory / f"{name}.csv"
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise ConfigError(f"{where}: no such table in api.trajectory_dir") from None
    except OSError:
        raise ConfigError(f"{where}: the table cannot be opened (not a readable regular file)") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError(f"{where}: not a regular file")
        if info.st_size > limit:
            raise ConfigError(f"{where}: {info.st_size} bytes is more than a table of {max_rows} rows may be")
        data = os.read(fd, limit + 1)
    except OSError:
        raise ConfigError(f"{where}: the table cannot be read") from None
    finally:
        os.close(fd)
    if len(data) > limit:
        raise ConfigError(f"{where}: larger than a table of {max_rows} rows may be")
    return parse_table(data, where, max_rows)


def parse_table(data: bytes, where: str, max_rows: int) -> list[list[float]]:
    """CSV with a header naming ``t_s`` and ``x_m``; finite numbers; messages name rows, not contents."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{where}: not UTF-8 text") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = [h.strip() for h in next(reader)]
    except (StopIteration, csv.Error):
        raise ConfigError(f"{where}: empty, or not CSV") from None
    if "t_s" not in header or "x_m" not in header:
        raise ConfigError(f"{where}: the header row must name the columns t_s and x_m")
    i_t, i_x = header.index("t_s"), header.index("x_m")
    rows: list[list[float]] = []
    try:
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(rows) >= max_rows:
                raise ConfigError(f"{where}: more than api.max_trajectory_points = {max_rows} rows")
            try:
                t_s, x_m = float(row[i_t]), float(row[i_x])
            except (IndexError, ValueError):
                raise ConfigError(f"{where}: row {line_no}: t_s and x_m must be numbers") from None
            if not (math.isfinite(t_s) and math.isfinite(x_m)):
                raise ConfigError(f"{where}: row {line_no}: t_s and x_m must be finite")
            rows.append([t_s, x_m])
    except csv.Error:
        raise ConfigError(f"{where}: not valid CSV") from None
    return rows
