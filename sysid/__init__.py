"""System identification: step tests on blocks, friction tests, fits and parameter sets."""

import labd.core  # noqa: F401  first: numba's kernels go to labd.core.numba_cache_dir(), not the source tree
