"""Control laws, the observer, anti-stiction, baselines and trajectories: pure computation."""

import labd.core  # noqa: F401  first: numba's kernels go to labd.core.numba_cache_dir(), not the source tree
