"""The ``labd`` commands, found by name (see :mod:`labd.cli`).

Each command module is light: it defines ``register(subparsers)`` with argparse and the standard library,
so that building the parser costs milliseconds (``labd CMD`` builds only CMD's module's parsers:
:data:`labd.cli.COMMAND_MODULES`). What a command needs to run
(the simulator, numba, scipy, the web stack, dask) is imported when it runs: in its handler, or, for a
handler whose module is itself heavy, through :func:`lazy`, as python-can imports a bus interface only
when it is asked for.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable

Handler = Callable[[argparse.Namespace], int]


def lazy(target: str) -> Handler:
    """The handler ``"module:function"``, imported when the command runs rather than when it is parsed."""
    module_name, _, attr = target.partition(":")

    def run(args: argparse.Namespace) -> int:
        handler: Handler = getattr(importlib.import_module(module_name), attr)
        return handler(args)

    run.__qualname__ = run.__name__ = target
    return run
