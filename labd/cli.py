"""The ``labd`` command line. Each command lives in a module with a ``register(subparsers)`` function.

The command modules are light (see :mod:`labd.commands`): ``labd --help`` builds the whole parser without
numpy, the config models, the simulator or the web stack; each command imports those when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, NoReturn

from labd.core.errors import LabError

#: modules that add sub-commands, each with the commands its ``register(subparsers)`` adds (it sets
#: ``func`` on each parser). A command line that names one of them builds only that module's parsers:
#: building all of them is most of a small command's start (argparse looks up a translation for every
#: string); ``labd --help``, no command or an unknown one build the whole parser.
COMMAND_MODULES: dict[str, tuple[str, ...]] = {
    "labd.commands.config_cmd": ("config", "backends"),
    "labd.commands.rigs_cmd": ("rigs",),
    "labd.commands.controllers_cmd": ("controllers",),
    "labd.commands.daq_cmd": ("daq-emulator",),
    "labd.commands.run_cmd": ("run",),
    "labd.commands.serve_cmd": ("serve", "token", "install-service"),
    "labd.commands.client_cmd": ("runs", "estop", "reset", "status"),
    "labd.commands.users_cmd": ("users", "audit"),
    "labd.commands.queue_cmd": ("queue",),
    "labd.commands.sysid_cmd": ("sysid", "params"),
    "labd.commands.logs_cmd": ("logs",),
    "labd.commands.replay_cmd": ("replay",),
    "labd.commands.sim_cmd": ("sim",),
    "labd.commands.sweep_cmd": ("sweep",),
    "labd.commands.tune_cmd": ("tune",),
    "labd.commands.tune_linear_cmd": ("tune-linear",),
}


class _Version(argparse.Action):
    """``--version``: the installed version, looked up only when asked for."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_: object) -> None:
        import labd

        print(f"labd {labd.__version__}")  # on stdout, as argparse's own version action
        parser.exit()


class _Parser(argparse.ArgumentParser):
    """argparse with labd's error style: one line on stderr, exit status 2 (no usage block)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"labd: error: {self.prog.removeprefix('labd ')}: {message} (see {self.prog} --help)\n")


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser for ``argv``: only the named command's module's parsers, or all of them."""
    parser = _Parser(prog="labd", description="Hardware-in-the-loop lab service for underactuated rigs.")
    parser.add_argument("--version", action=_Version, help="show the installed version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    command = argv[0] if argv else None  # an option first (``labd -h run``) is the whole parser's
    named = [module for module, commands in COMMAND_MODULES.items() if command in commands]
    for name in named or COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    try:
        with _ctrl_c_handled():
            return int(args.func(args) or 0)
    except LabError as err:
        print(f"labd: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("labd: interrupted", file=sys.stderr)
        return 130
    except OSError as err:  # a file or device the command was pointed at
        print(f"labd: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except Exception as err:  # never a traceback: validation should have named the key (a bug if not)
        print(f"labd: error: unexpected {type(err).__name__}: {_one_line(err)}", file=sys.stderr)
        return 2


@contextmanager
def _ctrl_c_handled() -> Iterator[None]:
    """SIGINT raises KeyboardInterrupt for the command, even when labd was started with it ignored.

    A shell's ``&``, ``nohup`` scripts and CI runners start a program with SIGINT ignored, and Python
    then keeps ignoring it. Every command's answer to SIGINT is an orderly stop (0 V, the log finished,
    a sweep's rows kept for ``--resume``, exit 130), which ``kill -INT`` must reach there too; ``serve``
    and ``daq-emulator`` install their own handlers in the same way.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


if __name__ == "__main__":
    sys.exit(main())
