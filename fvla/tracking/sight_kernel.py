"""The slab test of sight.py, compiled by numba: a jaw view casts its 2304 rays at ten boxes
(the jaw's sweep, the body and occluders, four finger boxes and the space between them). In
numpy each test's eighteen array operations over the rays cost about 47 µs, a third of a
view's rendering; here one pass over the rays costs 5."""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def slab_entry(origin: np.ndarray, inv: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) the parameter t >= 0 at which each ray ``origin + t * direction`` enters the box
    ``lo``-``hi`` (0 from inside it), inf where it misses; ``inv`` (3, N) holds 1 / direction
    per axis (finite: a direction parallel to a slab is given a tiny component)."""
    n = inv.shape[1]
    out = np.empty(n)
    for i in range(n):
        enter, leave = 0.0, math.inf
        for k in range(3):
            t1 = (lo[k] - origin[k]) * inv[k, i]
            t2 = (hi[k] - origin[k]) * inv[k, i]
            if t1 > t2:
                t1, t2 = t2, t1
            enter = max(enter, t1)
            leave = min(leave, t2)
        out[i] = enter if leave >= enter else math.inf
    return out
