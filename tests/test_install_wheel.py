"""An installed labd works anywhere: built as a wheel, installed in a fresh venv, run from an empty directory.

The venv gets labd from the wheel only; its dependencies come from this interpreter's site-packages
through a ``.pth`` line (a path line: the ``.pth`` files there, such as an editable install's finder,
are not run), so the test needs no network and no second copy of numpy & co.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from labd.config import config_dir, load_config
from logs.reader import open_log

ROOT = Path(__file__).resolve().parents[1]
#: what a wheel build needs of the checkout (not .git, .venv, caches, logs, tests)
_SKIP = {
    ".git",
    ".venv",
    "runs",
    "params",
    "build",
    "dist",
    "tests",
    "bench",
    "__pycache__",
    ".pytest_cache",
    ".mypy_cache",
    ".ruff_cache",
}


def _copy_source(dst: Path) -> Path:
    """A copy of the checkout to build from, so that the build leaves nothing in the real one."""

    def ignore(_: str, names: list[str]) -> list[str]:
        return [n for n in names if n in _SKIP or n.endswith(".egg-info")]

    shutil.copytree(ROOT, dst, symlinks=True, ignore=ignore)
    return dst


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _run(args: list[str], cwd: Path, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(args, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc


def test_the_shipped_configs_live_in_one_place() -> None:
    """``labd/configs`` is the only copy; the checkout's ``configs`` is a link to it (docs use that path)."""
    assert config_dir() == ROOT / "labd" / "configs"
    link = ROOT / "configs"
    assert link.is_symlink() and link.resolve() == config_dir().resolve()
    names = sorted(p.name for p in config_dir().glob("*.toml"))
    assert names == ["ball-beam.toml", "chapter3-cart.toml", "lab-cart.toml", "rolling-wheel.toml"]
    # the relative path from a checkout reads the same file as the packaged one
    assert load_config(link / "lab-cart.toml") == load_config()


@pytest.mark.long
@pytest.mark.slow
def test_a_wheel_install_runs_from_an_empty_directory(tmp_path: Path) -> None:
    src = _copy_source(tmp_path / "src")
    dist = tmp_path / "dist"
    # the build backend of this venv (the dev extras have it): no index needed, and no isolated env to set up
    build = ["wheel", "--no-deps", "--no-build-isolation", "--quiet", "-w", str(dist), str(src)]
    _run([sys.executable, "-m", "pip", *build], tmp_path)
    (wheel,) = dist.glob("labd-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    assert {
        "labd/configs/lab-cart.toml",
        "labd/configs/chapter3-cart.toml",
        "hw/can/daq.dbc",
        "labd/packaging/labd.service",
    } <= names
    assert not any(n.startswith(("configs/", "tests/")) for n in names)

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path)
    py = venv / "bin" / "python"
    purelib = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    site = Path(_run([str(py), "-c", purelib], tmp_path).stdout.strip())
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_labd_test_deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "--quiet",
            "--no-deps",
            "--no-index",
            str(wheel),
        ],
        tmp_path,
    )

    empty = tmp_path / "empty"
    empty.mkdir()
    imports = "import labd, logs, hw; print(labd.__file__, logs.__file__, hw.__file__)"
    where = _run([str(py), "-c", imports], empty)
    assert all(Path(p).is_relative_to(site) for p in where.stdout.split()), where.stdout

    labd = str(venv / "bin" / "labd")
    shown = json.loads(_run([labd, "config", "show"], empty).stdout)
    assert shown["name"] == "lab-cart"
    run = json.loads(_run([labd, "run", "trajectory", "--duration", "1", "--fast", "--json"], empty).stdout)
    n_ticks = round(1.0 * load_config().loop.rate_hz)
    assert run["status"] == "done" and run["ticks"] == n_ticks and run["faults"] == []
    log_path = empty / run["log"]
    assert log_path.is_file() and log_path.is_relative_to(empty / "runs")
    ticks = open_log(log_path).ticks()
    assert len(ticks) == n_ticks  # the writer process (a child of the installed labd) wrote every tick
    unit = _run([labd, "install-service", "--dry-run"], empty).stdout
    assert "ExecStart=" in unit
    assert sorted(p.name for p in empty.iterdir()) == ["runs"]  # nothing else written where it ran


def test_the_writer_process_gets_no_source_tree_on_its_path_when_labd_is_installed() -> None:
    from logs.writer import _child_env

    env = _child_env()
    assert env.get("PYTHONPATH") == os.environ.get("PYTHONPATH")  # labd is installed here (editable)
