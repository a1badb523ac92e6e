"""The vectorised geometry the scorer relies on, checked against shapely and hand values."""

from __future__ import annotations

import numpy as np
import shapely

from pipeline.pdms.areas import MapAreas
from pipeline.pdms.contacts import rects_intersect, segments_intersect_rects
from pipeline.pdms.geometry import box_corners, ego_footprint, relative_angle


def _random_rects(rng, n, spread):
    centers = rng.uniform(-spread, spread, (n, 2))
    heading = rng.uniform(-np.pi, np.pi, n)
    return box_corners(centers, heading, rng.uniform(0.2, 3.0, n), rng.uniform(0.2, 1.5, n))


def test_rect_intersection_equals_shapely_random():
    rng = np.random.default_rng(0)
    p, q = _random_rects(rng, 4000, 4.0), _random_rects(rng, 4000, 4.0)
    expected = shapely.intersects(shapely.polygons(p), shapely.polygons(q))
    assert 0.2 < expected.mean() < 0.8  # both outcomes well represented
    assert np.array_equal(rects_intersect(p, q), expected)


def test_rect_intersection_touching_and_near_touching():
    # Axis-aligned unit squares: sharing an edge or a corner intersects; 1e-9 m apart does not.
    base = box_corners(np.array([[0.0, 0.0]]), np.array([0.0]), 0.5, 0.5)
    offsets = np.array([[1.0, 0.0], [1.0, 1.0], [1.0 + 1e-9, 0.0], [0.0, 1.0 - 1e-9], [-1.0, -1.0 - 1e-9]])
    q = base + offsets[:, None, :]
    p = np.repeat(base, len(q), axis=0)
    assert rects_intersect(p, q).tolist() == [True, True, False, True, False]
    # rotated boxes at large (UTM-like) coordinates, touching corner to edge after a rigid move
    rng = np.random.default_rng(1)
    origin, angle = np.array([6.1e5, 4.2e6]), 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    p2, q2 = (p @ rot.T) + origin, (q @ rot.T) + origin
    expected = shapely.intersects(shapely.polygons(p2), shapely.polygons(q2))
    assert np.array_equal(rects_intersect(p2, q2), expected)
    many_p, many_q = _random_rects(rng, 500, 3.0) + origin, _random_rects(rng, 500, 3.0) + origin
    assert np.array_equal(rects_intersect(many_p, many_q),
                          shapely.intersects(shapely.polygons(many_p), shapely.polygons(many_q)))


def test_segment_rect_intersection_equals_shapely():
    rng = np.random.default_rng(2)
    seg = rng.uniform(-3, 3, (3000, 2, 2))
    rect = _random_rects(rng, 3000, 2.0)
    expected = shapely.intersects(shapely.linestrings(seg), shapely.polygons(rect))
    assert 0.2 < expected.mean() < 0.8
    assert np.array_equal(segments_intersect_rects(seg, rect), expected)
    # a segment lying exactly on an edge, and one ending exactly on a corner, touch
    unit = box_corners(np.zeros((2, 2)), np.zeros(2), 1.0, 1.0)
    on_edge = np.array([[[-3.0, 1.0], [3.0, 1.0]], [[1.0, 1.0], [2.0, 2.0]]])
    assert segments_intersect_rects(on_edge, unit).tolist() == [True, True]


def test_ego_footprint_of_the_pacifica():
    # rear axle at the origin heading +y: centre 1.461 m ahead; FL = centre + 2.588 forward + 1.1485 left
    corners, center = ego_footprint(np.array([0.0, 0.0, np.pi / 2]), 5.176, 2.297, 1.461)
    np.testing.assert_allclose(center, [0.0, 1.461], atol=1e-12)
    np.testing.assert_allclose(corners, [[-1.1485, 4.049], [-1.1485, -1.127], [1.1485, -1.127], [1.1485, 4.049]],
                               atol=1e-12)


def test_relative_angle_and_nan_rule():
    pose = np.array([[0.0, 0.0, 0.0]] * 4)
    points = np.array([[10.0, 0.0], [0.0, 5.0], [-1.0, -1.0], [0.0, 0.0]])
    angle = relative_angle(pose, points)
    np.testing.assert_allclose(angle[:3], [0.0, np.pi / 2, 3 * np.pi / 4], atol=1e-12)
    assert np.isnan(angle[3])  # coincident: NaN, so neither ahead (< 30 deg) nor behind (> 150 deg)


def test_map_areas_strict_containment_and_flags():
    # one roadblock y in [-2, 2] made of two lanes split at y = 0; lane_0 on the route
    rect = lambda y0, y1: np.array([[-10, y0], [10, y0], [10, y1], [-10, y1]], float)  # noqa: E731
    areas = MapAreas(["rb", "lane_0", "lane_1", "junction"], ["ROADBLOCK", "LANE", "LANE", "INTERSECTION"],
                     [rect(-2, 2), rect(-2, 0), rect(0, 2), rect(5, 6)], ["lane_0"])
    assert areas.contains(np.array([0]), np.array([[0.0, 2.0], [0.0, 1.999], [10.0, 0.0]])).tolist() == [
        [False, True, False]]  # on the boundary is outside
    box = lambda cy: np.array([[[1, cy + 0.5], [-1, cy + 0.5], [-1, cy - 0.5], [1, cy - 0.5]]], float)  # noqa: E731
    inside_lane0 = areas.ego_areas(box(-1.0), np.array([[0.0, -1.0]]), np.array([[0.0, -1.0]]))
    straddling = areas.ego_areas(box(0.2), np.array([[0.0, 0.2]]), np.array([[0.0, 0.2]]))
    edge = areas.ego_areas(box(1.5), np.array([[0.0, 1.5]]), np.array([[0.0, 5.5]]))  # top corners at y = 2
    assert (inside_lane0.multiple_lanes[0], inside_lane0.non_drivable[0], inside_lane0.oncoming[0]) == (
        False, False, False)
    assert (straddling.multiple_lanes[0], straddling.non_drivable[0], straddling.oncoming[0]) == (True, False, True)
    assert (edge.non_drivable[0], edge.oncoming[0], edge.in_intersection[0]) == (True, True, True)
