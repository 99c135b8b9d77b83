"""The bottom layer: what every other layer shares and which knows nothing of them.

:mod:`labd.core.errors` (the error classes), :mod:`labd.core.section` (the config section base),
:mod:`labd.core.safefiles` (opening files inside the daemon's folders), the version and numba's cache
folder. It imports nothing else of labd (an import-linter ``layers`` contract says so).
"""

from __future__ import annotations

import functools
import os

__all__ = ["__version__", "cache_dir", "numba_cache_dir"]


def cache_dir(name: str, env: str) -> str:
    """This user's cache folder ``name`` of labd: ``$<env>`` when set, else ``$XDG_CACHE_HOME/labd/<name>``
    (``~/.cache/labd/<name>``), never the source tree."""
    if os.environ.get(env):
        return os.environ[env]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "labd", name)


def numba_cache_dir() -> str:
    """Where numba keeps the kernels it compiles (``cache=True``): ``$NUMBA_CACHE_DIR`` when set, else
    ``$XDG_CACHE_HOME/labd/numba`` (``~/.cache/labd/numba``) — never the source tree or the installed
    package, which may be read-only and must not change when a run starts."""
    return cache_dir("numba", "NUMBA_CACHE_DIR")


# numba reads it once, when it is first imported; set here, it holds for every package that compiles
# kernels (each layer's __init__ imports labd.core first) and for every process labd starts
os.environ["NUMBA_CACHE_DIR"] = numba_cache_dir()


@functools.cache
def installed_version() -> str:
    """The installed distribution's version (importlib.metadata scans the installed distributions: a
    cost every ``labd`` start need not pay, so it is looked up on first use)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("labd")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "0.0.0+unknown"


def __getattr__(name: str) -> str:
    """``labd.core.__version__``, looked up on first use (PEP 562)."""
    if name == "__version__":
        return installed_version()
    raise AttributeError(f"module 'labd.core' has no attribute {name!r}")
