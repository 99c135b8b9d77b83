"""The layer order of docs/architecture.md holds in the code, and the drawn graphs are the measured ones.

The oracles are independent of labd: grimp's import graph of the source, the import-linter contracts
in pyproject.toml, and the package tree on disk.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parent.parent
LOWER = ("sysid", "hw", "rigs", "controllers", "logs", "labd.core")


def contracts() -> dict[str, dict[str, object]]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    return {c["type"]: c for c in config["tool"]["importlinter"]["contracts"]}


def test_the_layers_contract_is_the_documented_order() -> None:
    assert tuple(contracts()["layers"]["layers"]) == LOWER  # type: ignore[arg-type]
    independent = set(contracts()["independence"]["modules"])  # type: ignore[arg-type]
    rig_packages = {f"rigs.{p.parent.name}" for p in (ROOT / "rigs").glob("*/__init__.py")}
    assert independent == rig_packages


def test_no_lower_layer_imports_a_module_of_the_application() -> None:
    """Every module of labd but labd.core is forbidden below, so a new application module is too."""
    forbidden = set(contracts()["forbidden"]["forbidden_modules"])  # type: ignore[arg-type]
    application = {
        f"labd.{p.stem if p.suffix == '.py' else p.name}"
        for p in (ROOT / "labd").iterdir()
        if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").exists()
    } - {"labd.core"}
    assert application == forbidden
    graph = grimp.build_graph("labd", "hw", "rigs", "controllers", "logs", "sysid")
    for lower in ("hw", "rigs", "controllers", "logs", "sysid", "labd.core"):
        for module in {lower} | graph.find_descendants(lower):
            imported = graph.find_modules_directly_imported_by(module)
            above = {m for m in imported if m.startswith("labd.") and not m.startswith("labd.core")}
            assert not above, f"{module} imports {sorted(above)}"


def test_labd_core_imports_nothing_of_labd_or_the_layers() -> None:
    graph = grimp.build_graph("labd", "hw", "rigs", "controllers", "logs", "sysid")
    for module in {"labd.core"} | graph.find_descendants("labd.core"):
        for imported in graph.find_modules_directly_imported_by(module):
            assert imported.startswith("labd.core"), f"{module} imports {imported}"


def test_the_drawn_graphs_are_the_measured_ones() -> None:
    done = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "archgraph.py"), "--check"],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
