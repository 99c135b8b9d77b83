"""Rig models: one package per underactuated system (see rigs.base and docs/rigs.md)."""

import labd.core  # noqa: F401  first: numba's kernels go to labd.core.numba_cache_dir(), not the source tree
