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

#: modules that add sub-commands; each defines register(subparsers) and sets ``func`` on its parser
COMMAND_MODULES: list[str] = [
    "labd.commands.config_cmd",
    "labd.commands.rigs_cmd",
    "labd.commands.controllers_cmd",
    "labd.commands.daq_cmd",
    "labd.commands.run_cmd",
    "labd.commands.serve_cmd",
    "labd.commands.client_cmd",
    "labd.commands.users_cmd",
    "labd.commands.queue_cmd",
    "labd.commands.sysid_cmd",
    "labd.commands.logs_cmd",
    "labd.commands.replay_cmd",
    "labd.commands.sim_cmd",
    "labd.commands.sweep_cmd",
    "labd.commands.tune_cmd",
    "labd.commands.tune_linear_cmd",
]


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


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="labd", description="Hardware-in-the-loop lab service for underactuated rigs."
    )
    parser.add_argument("--version", action=_Version, help="show the installed version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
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
