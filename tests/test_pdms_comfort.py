"""Comfort: the filter matrices against scipy, and each of the six bounds on hand-made motion.

Savitzky-Golay filters of order p reproduce polynomials of degree <= p exactly (also at the edges in
"interp" mode), so a constant, a ramp or a parabola gives hand-computable filtered values.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import savgol_filter

from pipeline.pdms import constants as C
from pipeline.pdms.comfort import ComfortFilters

FILTERS = ComfortFilters()
T = np.arange(C.NUM_STATES) * C.DT  # 0 ... 4 s


def test_matrices_equal_scipy_savgol():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, C.NUM_STATES))
    delta = float(np.diff(T).mean())
    pairs = [(FILTERS.accel, dict(window_length=41, polyorder=2)),
             (FILTERS.pre_jerk, dict(window_length=8, polyorder=2)),
             (FILTERS.jerk, dict(window_length=41, polyorder=2, deriv=1, delta=delta)),
             (FILTERS.yaw_rate, dict(window_length=5, polyorder=2, deriv=1, delta=delta)),
             (FILTERS.yaw_accel, dict(window_length=5, polyorder=3, deriv=2, delta=delta))]
    for matrix, kw in pairs:
        np.testing.assert_allclose(x @ matrix.T, savgol_filter(x, axis=-1, mode="interp", **kw), atol=1e-12)


def _states(ax=None, ay=None, heading=None) -> np.ndarray:
    s = np.zeros((1, C.NUM_STATES, C.STATE_SIZE))
    for index, values in ((C.AX, ax), (C.AY, ay), (C.HEADING, heading)):
        if values is not None:
            s[0, :, index] = values
    return s


def _flag(states: np.ndarray, test: str) -> bool:
    return bool(FILTERS.tests(states)[0, C.COMFORT_TESTS.index(test)])


@pytest.mark.parametrize("ax, ok", [(2.39, True), (2.40, False), (-4.04, True), (-4.05, False)])
def test_lon_accel_bounds_strict(ax, ok):
    # constant a_x passes the quadratic fit unchanged: -4.05 < a < 2.40
    assert _flag(_states(ax=np.full(41, ax)), "lon_accel") is ok


@pytest.mark.parametrize("ay, ok", [(4.88, True), (4.89, False), (-4.88, True), (-4.89, False)])
def test_lat_accel_bound(ay, ok):
    assert _flag(_states(ay=np.full(41, ay)), "lat_accel") is ok


def _reference_jerk(x: np.ndarray) -> np.ndarray:
    """nuPlan's _extract_ego_jerk with scipy called directly: savgol(8, 2), round, savgol(41, 2, deriv 1)."""
    smoothed = np.round(savgol_filter(x, 8, 2, mode="interp"), 8)
    return np.round(savgol_filter(smoothed, 41, 2, deriv=1, delta=float(np.diff(T).mean()), mode="interp"), 8)


# The jerk metrics pre-smooth with the even window 8: scipy evaluates an even window's fit half a sample
# off centre, so the interior of a ramp of slope s comes out shifted by 0.05 s * s while interp mode fits
# the first and last 4 samples unshifted; the whole-horizon quadratic then reads slope 1.0507 s at the
# ends. The bounds therefore sit at s = 4.13 / 1.0507 = 3.931 (lon) and 8.37 / 1.0507 = 7.966 (magnitude).
RAMP_JERK_FACTOR = 1.0507377


@pytest.mark.parametrize("slope, ok", [(7.95, True), (7.98, False)])
def test_jerk_magnitude_bound(slope, ok):
    x = slope * T  # |a| = a for a >= 0
    assert np.abs(_reference_jerk(x)).max() == pytest.approx(RAMP_JERK_FACTOR * slope, rel=1e-6)
    assert _flag(_states(ax=x), "jerk_magnitude") is ok


@pytest.mark.parametrize("slope, ok", [(3.92, True), (3.94, False)])
def test_lon_jerk_bound(slope, ok):
    assert np.abs(_reference_jerk(slope * T)).max() == pytest.approx(RAMP_JERK_FACTOR * slope, rel=1e-6)
    assert _flag(_states(ax=slope * T), "lon_jerk") is ok


@pytest.mark.parametrize("c, ok", [(1.0, True), (1.05, False)])
def test_lon_jerk_alone_on_a_parabola(c, ok):
    # a_x = c ((t - 2)^2 - 2) stays in [-2c, 2c] (inside the accel bounds: the 41-sample quadratic fit
    # reproduces it exactly) while its slope 2c (t - 2) reaches 4c at both ends (+1.2 % from the even
    # window): 4.05 passes, 4.25 > 4.13 fails, lon_jerk alone.
    flags = FILTERS.tests(_states(ax=c * ((T - 2) ** 2 - 2)))[0]
    assert np.abs(_reference_jerk(c * ((T - 2) ** 2 - 2))).max() == pytest.approx(4.0496 * c, rel=1e-4)
    assert bool(flags[C.COMFORT_TESTS.index("lon_jerk")]) is ok
    assert flags[C.COMFORT_TESTS.index("lon_accel")]


@pytest.mark.parametrize("rate, ok", [(0.94, True), (0.96, False), (-0.96, False)])
def test_yaw_rate_bound_through_heading_wrap(rate, ok):
    # heading = rate * t, wrapped to [-pi, pi) as the simulator stores it (3.84 rad > pi after 4 s)
    heading = (rate * T + np.pi) % (2 * np.pi) - np.pi
    assert _flag(_states(heading=heading), "yaw_rate") is ok


@pytest.mark.parametrize("accel, ok", [(1.92, True), (1.94, False)])
def test_yaw_accel_bound(accel, ok):
    # heading = accel t^2 / 2: its second derivative is `accel`; bound 1.93 (several wraps of 2 pi)
    heading = (0.5 * accel * T**2 + np.pi) % (2 * np.pi) - np.pi
    assert _flag(_states(heading=heading), "yaw_accel") is ok


def test_oscillation_is_invisible_to_the_whole_horizon_fit():
    # a_x = 3 sin(2 pi t): far beyond 2.40 at its peaks, but one quadratic over 4 s sees ~0 (official)
    flags = FILTERS.tests(_states(ax=3 * np.sin(2 * np.pi * T)))[0]
    assert flags[C.COMFORT_TESTS.index("lon_accel")]
