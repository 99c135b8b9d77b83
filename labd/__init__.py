"""labd — hardware-in-the-loop lab service for underactuated rigs (inverted pendulum cart first).

The application; the layers below it are ``sysid``, ``hw``, ``rigs``, ``controllers``, ``logs`` and
:mod:`labd.core` (docs/architecture.md).
"""

from __future__ import annotations

from labd.core import installed_version, numba_cache_dir

__all__ = ["__version__", "numba_cache_dir"]


def __getattr__(name: str) -> str:
    """``labd.__version__``, looked up on first use (PEP 562)."""
    if name == "__version__":
        return installed_version()
    raise AttributeError(f"module 'labd' has no attribute {name!r}")
