"""What ``labd`` imports to start: the parser comes from light modules, each command's heavy libraries
only when that command runs. Structural, not timed (the speed is measured by ``python -m bench startup``):
a fresh interpreter runs the command and reports which modules it ended up with."""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys

import pytest

from labd import cli

#: libraries that cost tenths of a second each to import and that no ``labd --help`` needs
HEAVY = ("numba", "scipy", "matplotlib", "fastapi", "dask", "distributed", "optuna", "uvicorn", "httpx")
#: nor these, which are what the 0.3 s of ``labd --help`` cannot afford either
CONFIG_STACK = ("numpy", "pydantic", "rich", "can", "mcap")

_PROBE = """
import contextlib, io, json, sys
from labd.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        rc = main(sys.argv[1:])
    except SystemExit as exit_:
        rc = exit_.code
print(json.dumps({"rc": rc, "out": out.getvalue(), "modules": sorted(sys.modules)}))
"""


def _imported_by(*argv: str) -> tuple[int, str, set[str]]:
    """Exit status, output and the top-level packages imported by ``labd ARGV`` in a fresh interpreter."""
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, *argv], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.splitlines()[-1])
    return report["rc"], report["out"], {name.partition(".")[0] for name in report["modules"]}


@pytest.mark.parametrize("argv", [("--help",), ("run", "--help"), ("sim", "demo", "--help")])
def test_help_imports_no_heavy_library(argv: tuple[str, ...]) -> None:
    rc, out, packages = _imported_by(*argv)
    assert rc == 0 and "usage: labd" in out
    assert not packages & {*HEAVY, *CONFIG_STACK}, sorted(packages & {*HEAVY, *CONFIG_STACK})


def test_help_lists_every_command() -> None:
    """The light parser is the whole parser: every command is listed, none was dropped to save time."""
    _, out, _ = _imported_by("--help")
    for command in (
        "config",
        "rigs",
        "daq-emulator",
        "run",
        "serve",
        "token",
        "install-service",
        "runs",
        "estop",
        "reset",
        "status",
        "sysid",
        "logs",
        "replay",
        "sim",
        "sweep",
        "tune",
        "tune-linear",
    ):
        assert f"    {command} " in out or f"    {command}\n" in out, command


def test_rigs_lists_the_rigs_without_the_numerics() -> None:
    """``labd rigs`` reads the rigs' descriptions: axes and inputs, not their laws or simulators."""
    rc, out, packages = _imported_by("rigs")
    assert rc == 0
    for name in ("lab-cart", "ideal-cart", "ball-beam", "rolling-wheel"):
        assert name in out
    assert "cannot be loaded" not in out
    assert not packages & set(HEAVY), sorted(packages & set(HEAVY))


def test_version_is_the_installed_distributions() -> None:
    """``labd --version`` looks the version up only when asked, and says what pip installed."""
    from importlib.metadata import version

    rc, out, packages = _imported_by("--version")
    assert rc == 0 and out == f"labd {version('labd')}\n"
    assert not packages & {*HEAVY, *CONFIG_STACK}


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _help_tree(parser: argparse.ArgumentParser) -> list[str]:
    """A parser's help and, depth first, every sub-command's: what it accepts, option by option."""
    out = [parser.format_help()]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out.extend(_help_tree(sub))
    return out


def test_each_module_adds_the_commands_the_cli_lists_for_it() -> None:
    """The map a command line is built from is what each module's ``register`` really adds."""
    for name, commands in cli.COMMAND_MODULES.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(name).register(sub)
        assert tuple(sub.choices) == commands, name


def test_a_command_line_builds_only_its_command_and_parses_as_the_whole_parser() -> None:
    """``labd CMD …`` builds CMD's module alone; its parsers are the whole parser's, help and options
    alike, and command lines parse to the same arguments through either."""
    whole = cli.build_parser()
    full = _subcommands(whole)
    for commands in cli.COMMAND_MODULES.values():
        for command in commands:
            one = _subcommands(cli.build_parser([command]))
            assert set(one) == set(commands), command
            assert _help_tree(one[command]) == _help_tree(full[command]), command
    for argv in (
        ["config", "check", "--set", "loop.rate_hz=500"],
        ["rigs", "show", "ball-beam"],
        ["run", "trajectory", "--fast", "--duration", "1"],
        ["replay", "x.mcap", "--rerun"],
        ["estop"],
        ["status"],
    ):
        assert vars(cli.build_parser(argv).parse_args(argv)) == vars(whole.parse_args(argv)), argv
    # an option first, or no known command: the whole parser (so `labd -h run` lists every command)
    for argv in (["-h", "run"], ["--version"], ["nosuch"], []):
        assert set(_subcommands(cli.build_parser(argv))) == set(full), argv
