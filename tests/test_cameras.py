"""Rendered pinhole cameras: geometry against hand-computed projections, depth order, near-plane clipping."""

from __future__ import annotations

import numpy as np
import pytest

from data_prep.cameras import (
    AGENT_COLOUR,
    LANE_LINE,
    OFF_ROAD,
    RED_LIGHT_LANE,
    SKY,
    CameraFrame,
    lane_boundaries,
    render_cameras,
)
from pipeline.config import RenderConfig
from pipeline.scene import AGENT_TYPES, Lane, MapData, MapPolygon

CFG = RenderConfig()  # 128 x 64, 70 deg, cameras at +55 / 0 / -55 deg, 1.6 m high, 1.5 m ahead of the rear axle
FOCAL = 64 / np.tan(np.radians(35.0))  # pixels (final resolution)
CX, CY = 64.0, 32.0
LEFT, FRONT, RIGHT = 0, 1, 2
VEHICLE, PEDESTRIAN = AGENT_TYPES.index("VEHICLE"), AGENT_TYPES.index("PEDESTRIAN")
EMPTY_MAP = MapData([], [], np.zeros((0, 2), np.float32), [])


def frame(*boxes, types=None, pose=(0.0, 0.0, 0.0)) -> CameraFrame:
    b = np.array(boxes, np.float64).reshape(-1, 6)
    t = np.full(len(b), VEHICLE, np.int8) if types is None else np.array(types, np.int8)
    return CameraFrame(ego_pose=np.array(pose, np.float64), boxes=b, types=t)


def object_mask(image: np.ndarray, tol: float = 40.0) -> np.ndarray:
    """Pixels that are neither sky nor off-road ground (on a map without roads: the boxes)."""
    img = image.astype(np.float64)
    far = [np.linalg.norm(img - np.array(c, np.float64), axis=-1) > tol for c in (SKY, OFF_ROAD)]
    return far[0] & far[1]


def interior(mask: np.ndarray) -> np.ndarray:
    """The mask eroded by one pixel (drops the blended, outlined edges of a drawn shape)."""
    return mask & np.roll(mask, 1, 0) & np.roll(mask, -1, 0) & np.roll(mask, 1, 1) & np.roll(mask, -1, 1)


def colour_mask(image: np.ndarray, colour, tol: float = 60.0) -> np.ndarray:
    """Pixels of any shade of `colour` (faces are drawn at 0.6 ... 1.0 of it)."""
    img = image.astype(np.float64)
    c = np.array(colour, np.float64)
    shade = (img @ c) / (c @ c)
    return (np.linalg.norm(img - shade[..., None] * c, axis=-1) < tol) & (shade > 0.4)


def straight_road(x0=-50.0, x1=300.0, half=1.75) -> MapData:
    ring = np.array([[x0, half], [x1, half], [x1, -half], [x0, -half]], np.float32)
    return MapData(
        polygons=[MapPolygon("L", "LANE", ring), MapPolygon("R", "ROADBLOCK", ring)],
        lanes=[Lane("L", np.array([[x0, 0.0], [x1, 0.0]], np.float32))],
        route=np.zeros((0, 2), np.float32),
        route_lane_ids=[],
    )


def test_output_shape_and_dtype():
    out = render_cameras(EMPTY_MAP, [frame(), frame((20, 0, 0, 4, 2, 1.5))], CFG)
    assert out.shape == (2, 3, 64, 128, 3) and out.dtype == np.uint8
    custom = RenderConfig(width=96, height=48, camera_yaws_deg=[30.0, -30.0], supersample=1)
    assert render_cameras(EMPTY_MAP, [frame()], custom).shape == (1, 2, 48, 96, 3)


def test_background_horizon_row_follows_pitch():
    pitch = 10.0
    out = render_cameras(EMPTY_MAP, [frame()], RenderConfig(camera_pitch_deg=pitch))[0, FRONT]
    horizon = CY - FOCAL * np.tan(np.radians(pitch))  # 15.9
    column = out[:, 5].astype(int)
    assert (column[: int(horizon) - 1] == SKY).all() and (column[int(horizon) + 2 :] == OFF_ROAD).all()


def test_box_straight_ahead_is_centred_in_front_camera_only():
    # Box centre 21.5 m ahead of the rear axle: its rear face is 21.5 - 2 - 1.5 (camera mount) = 18 m from the camera.
    out = render_cameras(EMPTY_MAP, [frame((21.5, 0, 0, 4, 2, 1.5))], CFG)[0]
    assert not object_mask(out[LEFT]).any() and not object_mask(out[RIGHT]).any()
    rows, cols = np.nonzero(object_mask(out[FRONT]))
    d = 18.0
    assert abs((cols.min() + cols.max() + 1) / 2 - CX) <= 0.5
    assert abs((cols.max() + 1 - cols.min()) - FOCAL * 2.0 / d) <= 1.5  # width 2 m -> 10.2 px
    assert abs((rows.max() + 1) - (CY + FOCAL * 1.6 / d)) <= 1.0  # bottom edge on the ground, 1.6 m below
    assert abs(rows.min() - (CY + FOCAL * (1.6 - 1.5) / d)) <= 1.0  # top edge 0.1 m below the camera


def test_closer_box_is_larger_as_one_over_distance():
    # A box exactly as tall as the camera: its top edge lies on the horizon row, its bottom f * 1.6 / d below it.
    heights = {}
    for d in (8.0, 16.0, 32.0):
        out = render_cameras(EMPTY_MAP, [frame((1.5 + d + 2.0, 0, 0, 4, 2, 1.6))], CFG)[0, FRONT]
        rows, cols = np.nonzero(object_mask(out, tol=55.0))  # pixels at least about half covered
        heights[d] = rows.max() + 1 - rows.min()
        assert abs(rows.min() - CY) <= 1.0
        assert abs(heights[d] - FOCAL * 1.6 / d) <= 1.5  # 18.3, 9.1, 4.6 px (each edge rounds to a pixel)
        assert abs((cols.max() + 1 - cols.min()) - FOCAL * 2.0 / d) <= 1.5  # 22.8, 11.4, 5.7 px
    assert heights[8.0] > heights[16.0] > heights[32.0]


def test_box_to_the_left_appears_in_left_front_camera():
    # Bearing from the camera (1.5, 0): atan2(10, 8.5) = 49.6 deg, 5.4 deg right of the left camera's axis.
    out = render_cameras(EMPTY_MAP, [frame((10, 10, 0, 4, 2, 1.5))], CFG)[0]
    assert not object_mask(out[FRONT]).any() and not object_mask(out[RIGHT]).any()
    _, cols = np.nonzero(object_mask(out[LEFT]))
    expected = CX + FOCAL * np.tan(np.radians(55.0) - np.arctan2(10.0, 8.5))
    assert abs(cols.mean() - expected) <= 3.0
    mirrored = render_cameras(EMPTY_MAP, [frame((10, -10, 0, 4, 2, 1.5))], CFG)[0]
    assert object_mask(mirrored[RIGHT]).any() and not object_mask(mirrored[LEFT]).any()


def test_nearer_box_occludes_farther_one_whatever_the_input_order():
    near = (12.0, 0, 0, 4, 2, 1.5)  # a vehicle (blue) ...
    far = (40.0, 0, 0, 4, 6, 4.0)  # ... in front of a wider, taller box of another colour
    both = render_cameras(EMPTY_MAP, [frame(near, far, types=[VEHICLE, PEDESTRIAN])], CFG)[0, FRONT]
    swapped = render_cameras(EMPTY_MAP, [frame(far, near, types=[PEDESTRIAN, VEHICLE])], CFG)[0, FRONT]
    np.testing.assert_array_equal(both, swapped)
    near_only = object_mask(render_cameras(EMPTY_MAP, [frame(near)], CFG)[0, FRONT], tol=5)
    far_only = object_mask(render_cameras(EMPTY_MAP, [frame(far, types=[PEDESTRIAN])], CFG)[0, FRONT], tol=5)
    overlap = near_only & far_only
    assert overlap.sum() > 20  # both project there ...
    blue, red = colour_mask(both, AGENT_COLOUR["VEHICLE"]), colour_mask(both, AGENT_COLOUR["PEDESTRIAN"])
    inner = interior(overlap)
    assert blue[inner].all() and not red[inner].any()  # ... and the nearer one is what is seen
    assert red[interior(far_only & ~near_only)].all()  # the farther one is still drawn around it


def test_box_crossing_behind_the_camera_is_clipped_not_flipped():
    # 20 m long box alongside on the right, from 10 m behind to 10 m ahead: half of it is behind the camera.
    out = render_cameras(EMPTY_MAP, [frame((0.0, -3.0, 0, 20, 2, 1.5))], CFG)[0]
    rows, cols = np.nonzero(object_mask(out[FRONT]))
    assert len(rows) > 0
    assert cols.min() >= CX - 1 and rows.min() >= CY - 1  # right of centre, below the horizon (top 1.5 < 1.6 m)
    assert object_mask(out[RIGHT]).sum() > object_mask(out[FRONT]).sum()
    assert not object_mask(out[LEFT]).any()


def test_road_and_lane_lines_project_onto_the_ground():
    out = render_cameras(straight_road(), [frame()], CFG)[0, FRONT]
    sky_rows = out[: int(CY) - 1]
    assert (sky_rows == SKY).all()  # the road runs from behind the camera: nothing of it may flip into the sky
    # Bottom pixel row (centre v = 63.5) sees the ground at d = f * 1.6 / 31.5; the lane edges at y = +-1.75 m
    # project to u = CX -+ f * 1.75 / d.
    v = 63.5
    d = FOCAL * 1.6 / (v - CY)
    brightness = out[63].astype(int).sum(axis=1)
    left, right = np.argmax(brightness[:64]) + 0.5, 64 + np.argmax(brightness[64:]) + 0.5
    assert abs(left - (CX - FOCAL * 1.75 / d)) <= 1.0 and abs(right - (CX + FOCAL * 1.75 / d)) <= 1.0
    assert np.linalg.norm(out[63, int(left)].astype(float) - LANE_LINE) < 90  # a line pixel, mixed with the road
    assert (out[63, 60:68] != OFF_ROAD).any(axis=-1).all()  # road between the lines


def test_a_red_light_paints_its_lane_red_at_that_frame_only():
    # A connector 20 ... 40 m ahead of the rear axle, 18.5 ... 38.5 m from the camera 1.6 m up (pitch 0): its
    # ground rows are CY + FOCAL * 1.6 / d, i.e. 35.8 ... 39.9
    road = straight_road()
    ring = np.array([[20, 1.75], [40, 1.75], [40, -1.75], [20, -1.75]], np.float32)
    road.polygons.append(MapPolygon("C", "LANE_CONNECTOR", ring))
    road.lanes.append(Lane("C", np.array([[20, 0.0], [40, 0.0]], np.float32)))
    road.red_lights = ["C"]
    lit, unlit = render_cameras(road, [frame(), CameraFrame(np.zeros(3), np.zeros((0, 6)), np.zeros(0, np.int8),
                                                            red_lights=[])], CFG)
    red = colour_mask(lit[FRONT], RED_LIGHT_LANE, tol=30.0)
    rows, cols = np.nonzero(red)
    assert red.sum() > 20 and rows.min() >= 35 and rows.max() <= 40
    assert abs((cols.min() + cols.max() + 1) / 2 - CX) <= 1.0
    assert not colour_mask(unlit[FRONT], RED_LIGHT_LANE, tol=30.0).any()
    road.red_lights = []
    assert np.array_equal(render_cameras(road, [frame()], CFG)[0], unlit)


def test_lane_boundaries_drop_the_end_caps():
    lines = lane_boundaries(straight_road(0.0, 40.0))
    assert len(lines) == 2
    for line in lines:
        assert np.allclose(np.abs(line[:, 1]), 1.75) and np.ptp(line[:, 0]) == pytest.approx(40.0)


@pytest.mark.parametrize(
    "bad, field",
    [
        (CameraFrame(np.zeros(3), np.zeros((1, 5)), np.zeros(1, np.int8)), "CameraFrame.boxes"),
        (CameraFrame(np.zeros(3), np.array([[5, 0, 0, 4, 0, 1.5]]), np.zeros(1, np.int8)), "CameraFrame.boxes"),
        (CameraFrame(np.zeros(3), np.array([[5, 0, 0, 4, 2, 1.5]]), np.array([9], np.int8)), "CameraFrame.types"),
        (CameraFrame(np.array([0, np.nan, 0]), np.zeros((0, 6)), np.zeros(0, np.int8)), "CameraFrame.ego_pose"),
    ],
)
def test_bad_frames_name_the_field(bad, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        render_cameras(EMPTY_MAP, [bad], CFG)


def test_bad_config_names_the_setting():
    with pytest.raises(ValueError, match="fov_deg"):
        render_cameras(EMPTY_MAP, [frame()], RenderConfig(fov_deg=180.0))
