"""Results of slow, pure start-up computations kept on disk between commands (never in the source tree).

A fast run's first tick comes within a second only when its start does not redo, every time, what
depends on nothing but the config and the code: the DLA constants' linearised-stability verdict, the
machine's linear-algebra fingerprint (which would load scipy only to name its BLAS). Each result is
stored under ``$LABD_MEMO_DIR`` (default ``$XDG_CACHE_HOME/labd/memo``, else ``~/.cache/labd/memo``),
named by a hash of its key and of :func:`code_stamp`: an edit to the code, or another numpy or scipy,
gives another name, never a stale result. A file that cannot be read or written is recomputed; the
cache only ever saves time.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
import os
import pickle
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from labd.core import cache_dir

T = TypeVar("T")

#: the distributions whose numerics a memoised result may depend on (their version files' stat)
_DISTRIBUTIONS = ("numpy", "scipy")


def memo_dir() -> Path:
    """Where memoised results live."""
    return Path(cache_dir("memo", "LABD_MEMO_DIR"))


@functools.cache
def code_stamp(packages: tuple[str, ...]) -> str:
    """A hash of the source files of ``packages`` (labd's top-level packages, or files of them such as
    "labd/fingerprint.py"): each one's path, size and modification time, as numba's cache checks its
    own; and of the Python, numpy and scipy installed (their version files', found without importing)."""
    h = hashlib.sha256(sys.version.encode())
    for dist in _DISTRIBUTIONS:
        spec = importlib.util.find_spec(dist)
        origin = Path(spec.origin) if spec is not None and spec.origin else None
        h.update(f"{dist} {_stat(origin.with_name('version.py')) if origin else 'none'}\n".encode())
    root = _root()
    for package in packages:
        if package.endswith(".py"):
            h.update(f"{package} {_stat(root / package)}\n".encode())
            continue
        for dirpath, dirnames, filenames in os.walk(root / package):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            rel = os.path.relpath(dirpath, root)
            for name in sorted(filenames):
                if name.endswith(".py"):
                    h.update(f"{rel}/{name} {_stat(Path(dirpath, name))}\n".encode())
    return h.hexdigest()


def _root() -> Path:
    """The folder that holds labd's top-level packages (the checkout, or site-packages)."""
    return Path(__file__).resolve().parents[2]


def _stat(path: Path) -> str:
    try:
        st = path.stat()
    except OSError:
        return "missing"
    return f"{st.st_size} {st.st_mtime_ns}"


def remembered(kind: str, key: Any, compute: Callable[[], T], *, code: tuple[str, ...]) -> T:
    """``compute()``, or the value stored for (``kind``, ``key``, ``code``'s source) by an earlier call.

    ``key`` is JSON (sorted keys, other values as ``str``) and must name every input of ``compute``;
    ``code`` names the packages (or files) whose source it runs (:func:`code_stamp`); the value is
    pickled (floats come back bit for bit), in this user's cache as numba's own compiled code is.
    """
    text = json.dumps([kind, code_stamp(code), key], sort_keys=True, default=str)
    path = memo_dir() / kind / f"{hashlib.sha256(text.encode()).hexdigest()[:32]}.pickle"
    try:
        with open(path, "rb") as f:
            stored_key, value = pickle.load(f)
        if stored_key == text:  # not a hash collision
            return value
    except (OSError, EOFError, ValueError, TypeError, AttributeError, ImportError, pickle.UnpicklingError):
        pass  # not stored yet (or unreadable): computed, then stored
    value = compute()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")  # atomic: concurrent runs may race
        try:
            with os.fdopen(fd, "wb") as f:
                pickle.dump((text, value), f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except (OSError, pickle.PicklingError):
        pass  # a read-only or full cache: the value is still right, only not kept
    return value


__all__ = ["code_stamp", "memo_dir", "remembered"]
