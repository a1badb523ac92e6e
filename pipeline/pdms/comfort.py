"""C, comfort: six bounds on the filtered simulated motion, all strict, at every step (navsim_pdms.md §12).

The Savitzky-Golay filters (scipy, mode "interp") are linear maps of the 41 samples; they are built once
as 41 x 41 matrices from scipy itself and applied as products. Values are rounded to 8 decimals before the
bounds, as nuPlan does.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from pipeline.pdms import constants as C


def _savgol_matrix(n: int, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """M with M @ x == savgol_filter(x, window, order, deriv, delta, mode='interp') for x of length n."""
    return savgol_filter(np.eye(n), min(window, n), order, deriv=deriv, delta=delta, axis=0)


def _phase_unwrap(headings: np.ndarray) -> np.ndarray:
    adjust = np.zeros_like(headings)
    adjust[..., 1:] = np.cumsum(np.round(np.diff(headings, axis=-1) / (2.0 * np.pi)), axis=-1)
    return headings - 2.0 * np.pi * adjust


class ComfortFilters:
    """The filters nuPlan's comfort metrics apply to a rollout of n states at 0.1 s."""

    def __init__(self, n: int = C.NUM_STATES):
        delta = float(np.diff(np.arange(n) * C.DT).mean())
        self.accel = _savgol_matrix(n, n, 2)  # lon / lat acceleration: window = whole rollout
        self.pre_jerk = _savgol_matrix(n, 8, 2)  # acceleration smoothing inside the jerk metrics
        self.jerk = _savgol_matrix(n, n, 2, deriv=1, delta=delta)
        self.yaw_rate = _savgol_matrix(n, 5, 2, deriv=1, delta=delta)  # nuPlan does not forward the window
        self.yaw_accel = _savgol_matrix(n, 5, 3, deriv=2, delta=delta)

    def tests(self, states: np.ndarray) -> np.ndarray:
        """states (N, n, 11) -> (N, 6) bool in the order of constants.COMFORT_TESTS."""
        def apply(matrix: np.ndarray, signal: np.ndarray) -> np.ndarray:
            return np.round(signal @ matrix.T, 8)

        def within(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
            return np.all((values > lo) & (values < hi), axis=-1)

        ax, ay = states[..., C.AX], states[..., C.AY]
        yaw = _phase_unwrap(states[..., C.HEADING])
        return np.stack([
            within(apply(self.accel, ax), C.MIN_LON_ACCEL, C.MAX_LON_ACCEL),
            within(apply(self.accel, ay), -C.MAX_ABS_LAT_ACCEL, C.MAX_ABS_LAT_ACCEL),
            within(apply(self.jerk, apply(self.pre_jerk, np.hypot(ax, ay))), -C.MAX_ABS_JERK, C.MAX_ABS_JERK),
            within(apply(self.jerk, apply(self.pre_jerk, ax)), -C.MAX_ABS_LON_JERK, C.MAX_ABS_LON_JERK),
            within(apply(self.yaw_accel, yaw), -C.MAX_ABS_YAW_ACCEL, C.MAX_ABS_YAW_ACCEL),
            within(apply(self.yaw_rate, yaw), -C.MAX_ABS_YAW_RATE, C.MAX_ABS_YAW_RATE),
        ], axis=-1)
