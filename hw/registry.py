"""Backends by name: the built-ins plus third-party rigs from the ``labd.backends`` entry-point group.

Modules are imported lazily, so a missing vendor library fails with a clear error only when that
backend is asked for (as python-can does for its interfaces).
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import TYPE_CHECKING

from labd.errors import BackendNotFoundError, ConfigError

if TYPE_CHECKING:
    from hw.base import Backend, BackendSetup

ENTRY_POINT_GROUP = "labd.backends"

#: name -> "module:Class" of the backends shipped with labd
BUILTIN_BACKENDS: dict[str, str] = {
    "sim": "hw.sim:SimBackend",
    "can": "hw.can.backend:CanBackend",
}


def _entry_point_backends() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_backends() -> list[str]:
    """Every backend name that :func:`open_backend` accepts."""
    return sorted({**_entry_point_backends(), **BUILTIN_BACKENDS})


def backend_class(name: str) -> type[Backend]:
    """The backend class registered under ``name``."""
    from hw.base import Backend

    target = BUILTIN_BACKENDS.get(name) or _entry_point_backends().get(name)
    if target is None:
        raise BackendNotFoundError(
            f"unknown backend {name!r}; available: {', '.join(available_backends())}"
        )
    module_name, _, attr = target.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise BackendNotFoundError(f"backend {name!r} ({target}) cannot be loaded: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise ConfigError(f"backend {name!r} ({target}) is not a hw.base.Backend")
    return cls


def open_backend(name: str, setup: BackendSetup) -> Backend:
    """Create the named backend in the configured state from what a backend may see of the config."""
    return backend_class(name).from_setup(setup)
