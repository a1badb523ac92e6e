"""interpolate_track (NAVSIM's 2 Hz -> 10 Hz metric-cache rule) and the Objects built from tracks."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.pdms.observation import Objects, interpolate_track
from pipeline.scene import AGENT_TYPES

GRID = np.arange(51) * 0.1  # NAVSIM's 10 Hz query times


def test_linear_inside_invalid_outside():
    # A track seen at t = 1.0 and 2.0 s moving +4 m/s in x, slowing in vx from 4 to 2.
    t = np.array([1.0, 1.5, 2.0])
    states = np.array([[10.0, 0.0, 0.0, 4.0, 0.0], [12.0, 1.0, 0.0, 3.0, 0.0], [14.0, 2.0, 0.0, 2.0, 0.0]])
    out, valid = interpolate_track(t, states, GRID)
    # valid exactly on frames 10..20 (ends included)
    assert valid.tolist() == [10 <= k <= 20 for k in range(51)]
    assert np.all(out[~valid] == 0.0)
    # t = 1.2 s: 40 % of the way from frame 1.0 to 1.5 -> x = 10 + 0.4 * 2 = 10.8, y = 0.4, vx = 4 - 0.4 = 3.6
    np.testing.assert_allclose(out[12], [10.8, 0.4, 0.0, 3.6, 0.0], atol=1e-12)
    # t = 1.7 s: 40 % from 1.5 to 2.0 -> x = 12.8, y = 1.4, vx = 2.6
    np.testing.assert_allclose(out[17], [12.8, 1.4, 0.0, 2.6, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[20], states[2], atol=1e-12)


def test_heading_unwrapped_across_pi_then_wrapped():
    # 3.1 rad -> -3.1 rad is a turn of +0.0832 rad through pi, not -6.2 rad the long way round.
    t = np.array([0.0, 0.5])
    states = np.array([[0.0, 0.0, 3.1, 0.0, 0.0], [0.0, 0.0, -3.1, 0.0, 0.0]])
    out, valid = interpolate_track(t, states, np.array([0.0, 0.125, 0.375, 0.5]))
    step = 2 * np.pi - 6.2  # 0.0831853...
    expected = np.array([3.1, 3.1 + step / 4, 3.1 + 3 * step / 4 - 2 * np.pi, -3.1])
    assert valid.all()
    np.testing.assert_allclose(out[:, 2], expected, atol=1e-12)
    assert np.all(np.abs(out[:, 2]) <= np.pi)


def test_single_frame_track_frozen_everywhere():
    state = np.array([[5.0, -2.0, 0.3, 1.5, 0.5]])
    out, valid = interpolate_track(np.array([2.5]), state, GRID)
    assert valid.all()
    assert np.array_equal(out, np.repeat(state, 51, axis=0))


@pytest.mark.parametrize(
    "t, states, match",
    [
        (np.array([0.0, 0.0]), np.zeros((2, 5)), "strictly increasing"),
        (np.array([0.5, 0.0]), np.zeros((2, 5)), "strictly increasing"),
        (np.array([0.0, 0.5]), np.zeros((2, 4)), r"shape \(2, 5\)"),
        (np.array([]), np.zeros((0, 5)), "non-empty"),
        (np.array([0.0, 0.5]), np.array([[0, 0, 0, 0, 0], [np.nan, 0, 0, 0, 0]]), "finite"),
    ],
)
def test_bad_input_is_named(t, states, match):
    with pytest.raises(ValueError, match=match):
        interpolate_track(t, states, GRID)


def test_objects_first_appearance_attributes():
    vehicle, cone = AGENT_TYPES.index("VEHICLE"), AGENT_TYPES.index("TRAFFIC_CONE")
    frames = 5
    states = np.zeros((3, frames, 5))
    valid = np.zeros((3, frames), bool)
    # car_a appears at frame 2 at 0.04 m/s (stopped by the 0.05 m/s rule) and later speeds up
    valid[0, 2:] = True
    states[0, 2:, 3] = [0.03, 5.0, 9.0]
    states[0, 2:, 4] = [0.03, 0.0, 0.0]  # |v| = 0.0424 <= 0.05
    # cone: static class, stopped whatever its (zero) speed
    valid[1] = True
    # never observed: dropped
    objs = Objects.from_tracks(["car_a", "cone", "ghost"], np.array([vehicle, cone, vehicle]),
                               np.array([4.0, 0.5, 4.0]), np.array([2.0, 0.5, 2.0]), states, valid)
    assert objs.tokens == ["car_a", "cone"]
    assert objs.stopped.tolist() == [True, True]
    assert objs.is_agent.tolist() == [True, False]
    assert not objs.ignored.any()

    states[0, 2, 3] = 0.04  # |v| = 0.05 exactly: still stopped (<=)
    states[0, 2, 4] = 0.03
    assert Objects.from_tracks(["car_a"], np.array([vehicle]), np.array([4.0]), np.array([2.0]),
                               states[:1], valid[:1]).stopped.tolist() == [True]
    states[0, 2, 3] = 0.05  # |v| = 0.058 > 0.05: moving
    assert Objects.from_tracks(["car_a"], np.array([vehicle]), np.array([4.0]), np.array([2.0]),
                               states[:1], valid[:1]).stopped.tolist() == [False]


def test_object_corners_order():
    vehicle = AGENT_TYPES.index("VEHICLE")
    states = np.zeros((1, 1, 5))
    states[0, 0, :3] = [10.0, 5.0, np.pi / 2]  # facing +y
    objs = Objects.from_tracks(["car"], np.array([vehicle]), np.array([4.0]), np.array([2.0]), states,
                               np.ones((1, 1), bool))
    # FL, RL, RR, FR of a 4 x 2 box facing +y: front is +y, left is -x
    np.testing.assert_allclose(objs.corners()[0, 0], [[9, 7], [9, 3], [11, 3], [11, 7]], atol=1e-12)
