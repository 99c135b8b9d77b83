"""Generated copies of a kernel template with a rig's compiled functions bound as its globals.

numba compiles a call to a global compiled function statically and caches the result on disk; a compiled
function passed as an argument is neither (controllers.dla_kernel explains). So a template module's
source is copied, with one import line appended that rebinds its placeholders to the rig's functions,
into ``$LABD_KERNEL_DIR`` (default ``$XDG_CACHE_HOME/labd/kernels``, else ``~/.cache/labd/kernels``), one
file per (template source, rig functions, their modules' source) by content hash, so an edit to either
gives a new file instead of a stale compiled one, and imported from there; numba's own cache sits beside
it. Nothing is written into the source tree.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any

from labd.core import cache_dir


def kernel_dir() -> Path:
    """Where generated kernels and their numba cache live."""
    return Path(cache_dir("kernels", "LABD_KERNEL_DIR"))


def bind(template: ModuleType, functions: dict[str, Any]) -> ModuleType:
    """``template``'s source with each placeholder name in ``functions`` bound to that compiled function.

    Each function must be a module-level function of an importable module (its ``__module__`` and
    ``__name__`` are what the copy imports).
    """
    lines = [inspect.getsource(template), "\n# bound by controllers.kernel_build\n"]
    for name, fn in sorted(functions.items()):
        py = getattr(fn, "py_func", fn)
        # numba's cache checks only this file's own source: the bound module's goes into its name
        source = hashlib.sha256(inspect.getsource(sys.modules[py.__module__]).encode()).hexdigest()[:16]
        lines.append(f"from {py.__module__} import {py.__name__} as {name}  # noqa: E402, F811 ({source})\n")
    text = "".join(lines)
    folder = kernel_dir()
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    stem = template.__name__.rsplit(".", 1)[-1]
    mod_name = f"labd_kernel_{stem}_{digest}"
    loaded = sys.modules.get(mod_name)
    if loaded is not None and Path(str(loaded.__file__)).parent == folder:
        return loaded
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{mod_name}.py"
    if not path.is_file() or path.read_text() != text:
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")  # atomic: concurrent runs may race here
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(mod_name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    spec.loader.exec_module(module)
    return module
