"""Hardware I/O: one backend interface, a registry by name, the simulator and the CAN/serial DAQ.

The names below are imported on first use (PEP 562), so that a light submodule such as
:mod:`hw.can.protocol` does not bring the config models with it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import labd.core  # noqa: F401  first: numba's kernels go to labd.core.numba_cache_dir(), not the source tree

if TYPE_CHECKING:
    from hw.base import Backend, Clock, Lifecycle, Sample, StatusFlags
    from hw.registry import available_backends, backend_class, open_backend

#: public name -> the submodule that defines it
_EXPORTS = {
    "Backend": "hw.base",
    "Clock": "hw.base",
    "Lifecycle": "hw.base",
    "Sample": "hw.base",
    "StatusFlags": "hw.base",
    "available_backends": "hw.registry",
    "backend_class": "hw.registry",
    "open_backend": "hw.registry",
}

__all__ = [
    "Backend",
    "Clock",
    "Lifecycle",
    "Sample",
    "StatusFlags",
    "available_backends",
    "backend_class",
    "open_backend",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'hw' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
