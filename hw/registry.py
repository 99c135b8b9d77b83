"""Backends by name: the built-ins plus third parties' from the ``labd.backends`` entry-point group
(:class:`labd.core.registry.Registry`, as the rigs' ``rigs.registry``); ``hw.base`` is imported only
when a backend is asked for."""

from __future__ import annotations

from typing import TYPE_CHECKING

from labd.core.errors import BackendNotFoundError
from labd.core.registry import Registry

if TYPE_CHECKING:  # hw.base brings the config models: a light import of hw.registry does not
    from hw.base import Backend, BackendSetup

ENTRY_POINT_GROUP = "labd.backends"

#: name -> "module:Class" of the backends shipped with labd
BUILTIN_BACKENDS: dict[str, str] = {
    "sim": "hw.sim:SimBackend",
    "can": "hw.can.backend:CanBackend",
}

BACKENDS: Registry[Backend] = Registry(
    "backend", ENTRY_POINT_GROUP, BUILTIN_BACKENDS, "hw.base:Backend", missing=BackendNotFoundError
)


def available_backends() -> list[str]:
    """Every backend name that :func:`open_backend` accepts."""
    return BACKENDS.names()


def backend_class(name: str) -> type[Backend]:
    """The backend class registered under ``name``."""
    return BACKENDS.get(name)


def open_backend(name: str, setup: BackendSetup) -> Backend:
    """Create the named backend in the configured state from what a backend may see of the config."""
    return backend_class(name).from_setup(setup)
