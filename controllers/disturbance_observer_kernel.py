"""The disturbance observer's update ẑ ← [F G L] [ẑ; u; y] compiled, for rows wider than the carts'.

The same sums in the same order as :func:`controllers.disturbance_observer._rows_times` (the readable
reference): each row left to right, one rounding per product and per sum. numba emits no fused
multiply-add without ``fastmath``, so the two agree bit for bit; the tests hold them so.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from controllers.model import FloatArray


@njit(cache=True)
def rows_times(rows: FloatArray, v: FloatArray) -> FloatArray:
    """Each row of ``rows`` · ``v``, summed left to right."""
    n, k = rows.shape
    out = np.empty(n)
    for i in range(n):
        acc = rows[i, 0] * v[0]
        for j in range(1, k):
            acc += rows[i, j] * v[j]
        out[i] = acc
    return out
