"""Versioned parameter sets: TOML files with the fitted values and where they came from.

A set has ``[set]`` (name, kind, version, date, labd version, method), ``[plant]`` and/or
``[friction]`` (the values a config takes from it, see :mod:`sysid.config`), ``[fit]`` (intervals,
residuals, per-step figures) and ``[provenance]`` (run ids, log files, backend, the config the runs ran
with). Names are ``<kind>-v<NNN>``, numbered across the directory; a set is never overwritten.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from labd.core import __version__
from labd.core.errors import ConfigError
from sysid.config import CURRENT_FILE, ParamsConfig, read_current, read_set, set_path

SCHEMA_VERSION = 1
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_VERSION_RE = re.compile(r"-v(\d+)$")


@dataclass(frozen=True)
class SetInfo:
    name: str
    path: Path
    kind: str
    created_utc: str
    method: str
    plant: dict[str, Any]
    friction: dict[str, Any]


def params_dir(params: ParamsConfig) -> Path:
    """The directory of parameter sets (``params.dir``)."""
    return Path(params.dir)


def list_sets(directory: Path) -> list[SetInfo]:
    """Every readable set in ``directory``, oldest version first."""
    out: list[SetInfo] = []
    if not directory.is_dir():
        return out
    for path in sorted(directory.glob("*.toml")):
        try:
            data = read_set(directory, path.stem)
        except ConfigError:
            continue  # not a parameter set (someone's notes, a config): not listed
        meta = data["set"]
        out.append(
            SetInfo(
                name=path.stem,
                path=path,
                kind=str(meta.get("kind", "")),
                created_utc=str(meta.get("created_utc", "")),
                method=str(meta.get("method", "")),
                plant=dict(data.get("plant", {})),
                friction=dict(data.get("friction", {})),
            )
        )
    return sorted(out, key=lambda s: (_version(s.name), s.name))


def _version(name: str) -> int:
    m = _VERSION_RE.search(name)
    return int(m.group(1)) if m else 0


def next_name(directory: Path, kind: str) -> str:
    """``<kind>-v<N>`` with N one above the highest version in the directory."""
    existing = [_version(p.stem) for p in directory.glob("*.toml")] if directory.is_dir() else []
    return f"{kind}-v{max(existing, default=0) + 1:03d}"


def check_name(name: str) -> str:
    if not _NAME_RE.match(name) or name in ("current", CURRENT_FILE):
        raise ConfigError(
            f"parameter set name {name!r}: use letters, digits, '.', '_' and '-' (not 'current')"
        )
    return name


def write_set(
    directory: Path,
    *,
    kind: str,
    method: str,
    plant: Mapping[str, float] | None,
    friction: Mapping[str, float] | None,
    fit: Mapping[str, Any],
    provenance: Mapping[str, Any],
    name: str | None = None,
    notes: Sequence[str] = (),
    tables: Mapping[str, Mapping[str, Any]] | None = None,
) -> Path:
    """Write a new set (never overwriting one) and return its path.

    ``tables`` adds value tables beside ``[plant]``/``[friction]``: a controller set (``labd tune``) has
    ``[dla]``, ``[observer]`` and ``[antistiction]`` (see :mod:`sysid.config`).
    """
    directory.mkdir(parents=True, exist_ok=True)
    name = check_name(name) if name else next_name(directory, kind)
    path = set_path(directory, name)
    doc: dict[str, Any] = {
        "set": {
            "name": name,
            "kind": kind,
            "schema_version": SCHEMA_VERSION,
            "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "labd_version": __version__,
            "method": method,
        }
    }
    if notes:
        doc["set"]["notes"] = list(notes)
    if plant:
        doc["plant"] = dict(plant)
    if friction:
        doc["friction"] = dict(friction)
    for table, values in (tables or {}).items():
        doc[table] = dict(values)
    doc["fit"] = dict(fit)
    doc["provenance"] = dict(provenance)
    text = (
        f"# labd parameter set {name}: written by labd {__version__}; `labd params show {name}`.\n"
        f"# Point the controller at it with `labd params use {name}` (or --set params.rig={name}),\n"
        f"# the simulator with --set params.sim={name}.\n" + dumps_toml(doc)
    )
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        raise ConfigError(
            f"parameter set {name!r} already exists ({path}); sets are never overwritten"
        ) from None
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    return path


def use_set(directory: Path, name: str) -> Path:
    """Make ``name`` current (``params.rig = "current"`` follows it); ``none`` clears the choice."""
    pointer = directory / CURRENT_FILE
    if name.lower() == "none":
        pointer.unlink(missing_ok=True)
        return pointer
    read_set(directory, check_name(name))  # must exist and be a set
    tmp = pointer.with_suffix(".tmp")
    tmp.write_text(name + "\n", encoding="utf-8")
    tmp.replace(pointer)
    return pointer


def current_set(directory: Path) -> str:
    return read_current(directory)


# --- a small TOML writer (tables, arrays of scalars, strings, numbers, booleans) ----------------------


def dumps_toml(doc: Mapping[str, Any]) -> str:
    """TOML text for nested dicts of scalars and lists (None values are left out)."""
    lines: list[str] = []
    _emit_table(doc, [], lines)
    return "\n".join(lines).rstrip() + "\n"


def _emit_table(table: Mapping[str, Any], path: list[str], lines: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if v is not None and not isinstance(v, Mapping)}
    tables = {k: v for k, v in table.items() if isinstance(v, Mapping)}
    if path and (scalars or not tables):
        lines.append(f"[{'.'.join(_key(p) for p in path)}]")
    for k, v in scalars.items():
        lines.append(f"{_key(k)} = {_value(v)}")
    if path and (scalars or not tables):
        lines.append("")
    for k, v in tables.items():
        _emit_table(v, [*path, k], lines)


def _key(k: str) -> str:
    return k if re.match(r"^[A-Za-z0-9_-]+$", k) else _string(k)


def _string(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return f'"{out}"'


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        items = [x for x in v if x is not None]
        if any(isinstance(x, Mapping) for x in items):
            return "[" + ", ".join(_inline(x) for x in items) + "]"
        return "[" + ", ".join(_value(x) for x in items) + "]"
    if hasattr(v, "item"):  # numpy scalars
        return _value(v.item())
    return _string(str(v))


def _inline(v: Any) -> str:
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_inline(x)}" for k, x in v.items() if x is not None) + " }"
    return _value(v)
