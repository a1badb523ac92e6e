"""Piecewise-linear interpolation with scipy's `interp1d(kind="linear")` arithmetic.

NAVSIM samples trajectories and ground-truth tracks with `interp1d`; reproducing its exact formula (the
segment is found with a left `searchsorted`, then `y_lo + slope * (x - x_lo)`) keeps our states within
rounding of the official ones, which matters for the boundary-exact golden scenes.
"""

from __future__ import annotations

import numpy as np


def linear_interpolate(x: np.ndarray, y: np.ndarray, x_new: np.ndarray) -> np.ndarray:
    """x (K,) increasing, y (K, ...) values, x_new (M,) inside [x[0], x[-1]] -> (M, ...)."""
    hi = np.clip(np.searchsorted(x, x_new, side="left"), 1, len(x) - 1)
    lo = hi - 1
    x_lo, x_hi = x[lo], x[hi]
    y_lo, y_hi = y[lo], y[hi]
    extra = (1,) * (y.ndim - 1)
    slope = (y_hi - y_lo) / (x_hi - x_lo).reshape(-1, *extra)
    return slope * (x_new - x_lo).reshape(-1, *extra) + y_lo
