"""data_prep.builder and data_prep.route on hand-made scenes whose answers are worked out by hand.

The road: three parallel lanes (right R, middle M, left L; 3.5 m wide) in three 10 Hz segments A [0, 120),
B [120, 300), C [300, 450) m, laid out along a global direction THETA from OFFSET, so that every expected
value below (in the ego frame) is independent of where the scene sits in the world.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
import shapely

from data_prep import builder
from data_prep.builder import GlobalScene, Track, build_sample, ego_params_from_box, rear_axle_states
from data_prep.geometry import rotate
from data_prep.route import instruction, navsim_command
from pipeline.config import RenderConfig
from pipeline.scene import (
    AGENT_FRAMES,
    AGENT_TYPES,
    COMMAND_LEFT,
    COMMAND_RIGHT,
    COMMAND_STRAIGHT,
    COMMAND_UNKNOWN,
    EgoParams,
    Lane,
    MapData,
    MapPolygon,
)

THETA = 0.5
OFFSET = np.array([1000.0, -500.0])
WIDTH = 3.5
SEGMENTS = {"A": (0.0, 120.0), "B": (120.0, 300.0), "C": (300.0, 450.0)}
LATERAL = {"R": -WIDTH, "M": 0.0, "L": WIDTH}
EGO = EgoParams(length=4.8, width=2.0, rear_axle_to_center=1.5, wheel_base=2.8, height=1.6)
T, T0, SPEED = 120, 30, 10.0
LEAD_LAST = 74  # the lead car is recorded up to this frame


def world(s, lat) -> np.ndarray:
    """Road coordinates (along, left) -> global x, y."""
    return OFFSET + rotate(np.stack(np.broadcast_arrays(s, lat), axis=-1).astype(float), THETA)


def road_map() -> MapData:
    lanes, polygons = [], []
    for seg, (s0, s1) in SEGMENTS.items():
        s = np.linspace(s0, s1, 13)
        for name, lat in LATERAL.items():
            nxt = {"A": "B", "B": "C"}.get(seg)
            left = {"R": "M", "M": "L"}.get(name)
            right = {"L": "M", "M": "R"}.get(name)
            lanes.append(Lane(f"{name}{seg}", world(s, lat), successors=[f"{name}{nxt}"] if nxt else [],
                              left=f"{left}{seg}" if left else None, right=f"{right}{seg}" if right else None,
                              speed_limit=15.0))
            ring = np.vstack([world(s, lat + WIDTH / 2), world(s[::-1], lat - WIDTH / 2)])
            polygons.append(MapPolygon(f"{name}{seg}", "LANE", ring))
        block = np.vstack([world(s, 1.5 * WIDTH), world(s[::-1], -1.5 * WIDTH)])
        polygons.append(MapPolygon(f"roadblock:{seg}", "ROADBLOCK", block))
    return MapData(polygons=polygons, lanes=lanes, route=np.zeros((0, 2)), route_lane_ids=[])


def track(token: str, s: np.ndarray, lat: np.ndarray, valid: np.ndarray, speed: float,
          length: float = 4.5, width: float = 1.9) -> Track:
    """A car driving along the road at `speed` (lat may change; heading follows the path)."""
    dlat = np.gradient(lat, 0.1) if len(lat) > 1 else np.zeros_like(lat)
    states = np.zeros((T, 7))
    states[:, 0:2] = world(s, lat)
    states[:, 2] = THETA + np.arctan2(dlat, speed)
    states[:, 3:5] = rotate(np.stack([np.full(T, speed), dlat], axis=1), THETA)
    return Track(token, "VEHICLE", length, width, 1.5, states, valid)


def straight_scene(ego_lat: np.ndarray | None = None) -> GlobalScene:
    t = np.arange(T) * 0.1
    all_frames = np.ones(T, bool)
    ego_lat = np.zeros(T) if ego_lat is None else ego_lat
    tracks = [
        track("ego", 20.0 + SPEED * t, ego_lat, all_frames, SPEED, length=EGO.length, width=EGO.width),
        track("lead", 70.0 + 8.0 * (t - 3.0), np.full(T, WIDTH), np.arange(T) <= LEAD_LAST, 8.0),
        track("late", np.full(T, 60.0), np.full(T, -WIDTH), np.arange(T) >= 40, 0.0),  # appears at t0 + 1 s
        track("far", np.full(T, 400.0), np.zeros(T), all_frames, 0.0),  # 350 m ahead of the ego
        track("gone", np.full(T, 40.0), np.full(T, WIDTH), np.arange(T) <= 20, 0.0),  # left before t0
    ]
    return GlobalScene(source="test", log="straight", tracks=tracks, map=road_map(), location="TestLand")


@pytest.fixture(scope="module")
def straight_sample():
    return build_sample(straight_scene(), 0, T0, ego_params=EGO)


def test_expert_and_history_in_the_rear_axle_frame(straight_sample):
    # Constant 10 m/s straight ahead: expert k at 5 (k + 1) m, history at -15, -10, -5, 0 m.
    np.testing.assert_allclose(straight_sample.expert, [[5.0 * (k + 1), 0.0, 0.0] for k in range(8)], atol=1e-4)
    expected = np.zeros((4, 7))
    expected[:, 0] = [-15.0, -10.0, -5.0, 0.0]
    expected[:, 3] = SPEED
    np.testing.assert_allclose(straight_sample.ego_history, expected, atol=1e-4)
    assert straight_sample.ego_history.dtype == np.float32 and straight_sample.expert.dtype == np.float32


def test_agents_transform_selection_and_validity(straight_sample):
    agents = straight_sample.agents
    assert agents.tokens == ["lead", "late"]  # ego, "far" (350 m) and "gone" (before t0) are not agents
    assert agents.states.shape == (2, AGENT_FRAMES, 5) and agents.valid.shape == (2, AGENT_FRAMES)
    k = np.arange(AGENT_FRAMES)
    # lead: centre 20 m ahead of the ego centre, i.e. 21.5 m ahead of its rear axle, 3.5 m left, 8 m/s.
    lead = agents.states[0]
    alive = T0 + k <= LEAD_LAST  # agent frames 0..44
    assert (agents.valid[0] == alive).all() and alive.sum() == 45
    np.testing.assert_allclose(lead[alive, 0], 21.5 + 0.8 * k[alive], atol=1e-3)
    np.testing.assert_allclose(lead[alive, 1:], np.tile([WIDTH, 0.0, 8.0, 0.0], (alive.sum(), 1)), atol=1e-4)
    assert (lead[~alive] == 0).all()
    # late: appears at frame 40 = agent frame 10, standing 11.5 m ahead in the right lane.
    assert (agents.valid[1] == (k >= 10)).all()
    np.testing.assert_allclose(agents.states[1, 10], [11.5, -WIDTH, 0.0, 0.0, 0.0], atol=1e-4)
    assert agents.types.tolist() == [AGENT_TYPES.index("VEHICLE")] * 2
    np.testing.assert_allclose(agents.size, [[4.5, 1.9, 1.5]] * 2)


def test_route_command_and_instruction_on_a_straight_road(straight_sample):
    m = straight_sample.map
    assert m.route_lane_ids == ["MA", "MB"]
    # From 10 m behind the ego centre at t0 - 1.5 s (s = 35 m) to 120 m past it at t0 + 4 s (s = 90 m), in the
    # frame of the rear axle at s = 48.5 m.
    np.testing.assert_allclose(m.route[0], [25.0 - 48.5, 0.0], atol=1e-3)
    np.testing.assert_allclose(m.route[-1], [210.0 - 48.5, 0.0], atol=1e-3)
    assert np.abs(m.route[:, 1]).max() < 1e-3
    assert straight_sample.command == COMMAND_STRAIGHT
    assert straight_sample.instruction == "keep lane and go straight"


def test_map_is_cropped_to_the_radius_and_transformed(straight_sample):
    m = straight_sample.map
    ids = {p.id for p in m.polygons}
    # Segment C starts 250 m ahead of the ego centre and the route ends inside B: C is dropped.
    assert ids == {f"{n}{s}" for n in "RML" for s in "AB"} | {"roadblock:A", "roadblock:B"}
    lanes = {ln.id: ln for ln in m.lanes}
    assert set(lanes) == {f"{n}{s}" for n in "RML" for s in "AB"}
    assert lanes["MB"].successors == []  # MC was cut: topology only refers to kept lanes
    assert lanes["MA"].successors == ["MB"] and lanes["MA"].left == "LA" and lanes["MA"].right == "RA"
    np.testing.assert_allclose(lanes["MA"].centerline[0], [0.0 - 48.5, 0.0], atol=1e-3)
    np.testing.assert_allclose(lanes["LB"].centerline[-1], [300.0 - 48.5, WIDTH], atol=1e-3)
    assert lanes["MA"].speed_limit == 15.0
    # The expert lies inside the drivable (ROADBLOCK) polygons.
    drivable = shapely.union_all([shapely.Polygon(p.exterior) for p in m.polygons if p.type == "ROADBLOCK"])
    assert shapely.contains_xy(drivable, straight_sample.expert[:, 0], straight_sample.expert[:, 1]).all()


def test_meta(straight_sample):
    assert straight_sample.meta == {"source": "test", "log": "straight", "ego_id": "ego", "t0": 3.0,
                                    "location": "TestLand", "ego": asdict(EGO)}
    assert straight_sample.key == "test|straight|ego|3.00"


def test_lane_change_to_the_left_along_the_route():
    t = np.arange(T)
    u = np.clip((t - 40) / 21.0, 0.0, 1.0)
    lat = WIDTH * (3 * u**2 - 2 * u**3)  # middle -> left lane over frames 40..61, 1.75 m crossed at 50.5
    sample = build_sample(straight_scene(lat), 0, T0, ego_params=EGO)
    assert sample.map.route_lane_ids[:2] == ["MA", "LA"]
    # The route switches lanes at frame 51 (the first frame nearer the left lane), ego centre s = 71 m, over
    # 3 s of travel at ~10.3 m/s (31 m): s = 55.6 ... 86.4. From the rear axle (s = 48.5) the point 20 m along
    # the route is 12.9 m up that 31.1 m diagonal: 3.5 * 12.9 / 31.1 = 1.45 m to the left -> still "straight".
    assert sample.command == COMMAND_STRAIGHT
    assert sample.instruction == "change lanes to the left, then go straight"
    line = shapely.LineString(sample.map.route)
    y_at = lambda x: float(shapely.intersection(line, shapely.LineString([(x, -20), (x, 20)])).coords[0][1])  # noqa: E731
    assert abs(y_at(-10.0)) < 1e-3 and abs(y_at(60.0) - WIDTH) < 1e-3  # old lane behind, new lane ahead
    # After the change, the same window seen later has no lane change left to make.
    later = build_sample(straight_scene(lat), 0, 70, ego_params=EGO)  # centre at s = 90 m, past 86.4
    assert later.instruction == "keep lane and go straight"


def test_build_sample_needs_the_ego_over_the_whole_window():
    scene = straight_scene()
    with pytest.raises(ValueError, match="not recorded"):
        build_sample(scene, 0, 10)  # history would start before the recording
    with pytest.raises(ValueError, match="not recorded"):
        build_sample(scene, 0, T - 40)  # t0 + 4 s is past the end
    scene.tracks[0].valid[T0 + 12] = False
    with pytest.raises(ValueError, match="not recorded"):
        build_sample(scene, 0, T0)


def test_without_lanes_there_is_no_route_and_the_command_is_unknown():
    scene = straight_scene()
    scene.map = MapData(polygons=[p for p in scene.map.polygons if p.type == "ROADBLOCK"], lanes=[],
                        route=np.zeros((0, 2)), route_lane_ids=[])
    sample = build_sample(scene, 0, T0, ego_params=EGO)
    assert sample.command == COMMAND_UNKNOWN and len(sample.map.route) == 0 and sample.map.route_lane_ids == []
    assert sample.instruction == "drive on, no route given"


def test_cameras_get_the_sample_frame_scene(monkeypatch):
    import data_prep.cameras as cameras

    seen = {}

    def fake_render(map_data, frames, cfg):
        seen.update(map=map_data, frames=frames)
        return np.zeros((len(frames), 3, cfg.height, cfg.width, 3), np.uint8)

    monkeypatch.setattr(cameras, "render_cameras", fake_render)
    sample = build_sample(straight_scene(), 0, T0, ego_params=EGO, render=RenderConfig(width=8, height=4))
    assert sample.cameras.shape == (2, 3, 4, 8, 3)
    before, now = seen["frames"]
    np.testing.assert_allclose(before.ego_pose, [-5.0, 0.0, 0.0], atol=1e-6)  # t0 - 0.5 s
    np.testing.assert_allclose(now.ego_pose, [0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(now.boxes, [[21.5, WIDTH, 0.0, 4.5, 1.9, 1.5]], atol=1e-4)  # "late" not there yet
    np.testing.assert_allclose(before.boxes, [[17.5, WIDTH, 0.0, 4.5, 1.9, 1.5]], atol=1e-4)
    assert seen["map"] is sample.map


def test_red_lights_at_t0_and_at_each_camera_frame(monkeypatch):
    import data_prep.cameras as cameras

    seen = {}
    monkeypatch.setattr(cameras, "render_cameras", lambda m, frames, cfg: seen.update(frames=frames) or
                        np.zeros((len(frames), 3, cfg.height, cfg.width, 3), np.uint8))
    scene = straight_scene()
    turns_red = np.arange(T) >= T0  # red from t0 on: green in the t0 - 0.5 s camera frame
    scene.red_lights = {"MB": turns_red, "LB": ~turns_red, "nowhere": np.ones(T, bool)}
    sample = build_sample(scene, 0, T0, ego_params=EGO, render=RenderConfig(width=8, height=4))
    assert sample.map.red_lights == ["MB"]  # lanes of the map only
    assert [f.red_lights for f in seen["frames"]] == [["LB"], ["MB"]]
    scene = straight_scene()
    scene.red_lights = {"MB": np.ones(T - 1, bool)}
    with pytest.raises(ValueError, match=r"red_lights of lanes \['MB'\] must be"):
        build_sample(scene, 0, T0, ego_params=EGO)


def test_real_rendering_shape():
    render = RenderConfig(width=16, height=8, supersample=1)
    sample = build_sample(straight_scene(), 0, T0, ego_params=EGO, render=render)
    assert sample.cameras.shape == (2, 3, 8, 16, 3) and sample.cameras.dtype == np.uint8
    off = build_sample(straight_scene(), 0, T0, ego_params=EGO, render=RenderConfig(enabled=False))
    assert off.cameras is None


def test_rear_axle_kinematics_on_a_circle():
    # Rear axle on a circle of radius R at speed v (heading tangent, no slip); centre d ahead of it.
    R, v, d, dt = 20.0, 5.0, 1.5, 0.1
    w = v / R
    t = np.arange(40) * dt
    phi = w * t
    h = phi + np.pi / 2
    u = np.stack([np.cos(h), np.sin(h)], 1)
    n = np.stack([-np.sin(h), np.cos(h)], 1)
    rear = R * np.stack([np.cos(phi), np.sin(phi)], 1)
    rear_v = v * u
    rear_a = -(v**2 / R) * np.stack([np.cos(phi), np.sin(phi)], 1)
    centre = np.zeros((len(t), 7))
    centre[:, 0:2] = rear + d * u
    centre[:, 2] = h
    centre[:, 3:5] = rear_v + w * d * n
    centre[:, 5:7] = rear_a - w**2 * d * u
    out = rear_axle_states(centre, d, dt)
    np.testing.assert_allclose(out[:, 0:2], rear, atol=1e-9)
    np.testing.assert_allclose(out[:, 3:5], rear_v, atol=1e-9)  # no lateral slip at the rear axle
    np.testing.assert_allclose(out[:, 5:7], rear_a, atol=1e-9)


def test_ego_params_from_box_scales_the_pacifica():
    pacifica = EgoParams()
    assert ego_params_from_box(pacifica.length, pacifica.width, pacifica.height) == pytest.approx(pacifica)
    small = ego_params_from_box(4.0, 1.8)
    assert small.rear_axle_to_center == pytest.approx(1.461 * 4.0 / 5.176)
    assert small.wheel_base == pytest.approx(3.089 * 4.0 / 5.176)
    assert (small.length, small.width, small.height) == (4.0, 1.8, pacifica.height)


def _bent(angle: float, pose=(0.0, 0.0, 0.0)) -> int:
    """Route 10 m along x from the origin, then 30 m at `angle`; the point 20 m ahead is 10 m up the bend."""
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0 + 30 * np.cos(angle), 30 * np.sin(angle)]])
    return navsim_command(route, np.array(pose))


def test_navsim_command_rule():
    assert _bent(0.0) == COMMAND_STRAIGHT
    assert _bent(np.pi / 2) == COMMAND_LEFT  # target at (10, 10)
    assert _bent(-np.pi / 2) == COMMAND_RIGHT
    edge = np.arcsin(0.2)  # target exactly 2 m to the side
    assert _bent(edge + 1e-6) == COMMAND_LEFT and _bent(edge - 1e-3) == COMMAND_STRAIGHT
    assert _bent(-edge - 1e-6) == COMMAND_RIGHT and _bent(-edge + 1e-3) == COMMAND_STRAIGHT
    assert navsim_command(None, np.zeros(3)) == COMMAND_UNKNOWN
    assert navsim_command(np.zeros((0, 2)), np.zeros(3)) == COMMAND_UNKNOWN


def test_navsim_command_uses_the_route_pose_not_the_ego_heading():
    # Ego 1 m beside a straight route, heading 45 degrees off it: still straight (frame of the route pose).
    assert _bent(0.0, pose=(3.0, 1.0, np.pi / 4)) == COMMAND_STRAIGHT
    # Ego already 5 m along: the target (25 m along) is 15 m up a 90-degree bend.
    assert _bent(np.pi / 2, pose=(5.0, 0.0, 0.0)) == COMMAND_LEFT
    # Past the end the end point is the target: a route that bends right 2.5 m before its end.
    route = np.array([[0.0, 0.0], [7.5, 0.0], [7.5, -2.5]])
    assert navsim_command(route, np.zeros(3)) == COMMAND_RIGHT


def test_instruction_words():
    assert instruction(COMMAND_STRAIGHT, None, None) == "keep lane and go straight"
    assert instruction(COMMAND_LEFT, None, "left") == "turn left at the intersection"
    assert instruction(COMMAND_STRAIGHT, None, "left") == "turn left at the intersection"  # the turn is further on
    assert instruction(COMMAND_STRAIGHT, None, "straight") == "go straight through the intersection"
    assert instruction(COMMAND_LEFT, "left", None) == "change lanes to the left"  # the bend is the change itself
    assert instruction(COMMAND_STRAIGHT, "right", None) == "change lanes to the right, then go straight"
    assert instruction(COMMAND_RIGHT, None, None) == "follow the road to the right"
    assert (instruction(COMMAND_RIGHT, "left", "right")
            == "change lanes to the left, then turn right at the intersection")
    assert instruction(COMMAND_UNKNOWN, None, None) == "drive on, no route given"


def test_scene_index_is_built_once():
    scene = straight_scene()
    build_sample(scene, 0, T0, ego_params=EGO)
    index = scene._index
    build_sample(scene, 0, T0 + 5, ego_params=EGO)
    assert scene._index is index and isinstance(index, builder._SceneIndex)


def test_a_lane_change_that_clips_every_route_piece_to_nothing_gives_no_route():
    """Two side-by-side 3 m lanes, the ego on one and then on the other: the lane-change transition (at least
    LANE_CHANGE_MIN_M) cuts the first lane to nothing behind the ego and starts past the second one's end."""
    from data_prep.route import LaneGraph, build_route

    lanes, polygons = [], []
    for name, y in (("A", 0.0), ("B", WIDTH)):
        lanes.append(Lane(name, np.array([[0.0, y], [3.0, y]]), successors=[], left=None, right=None,
                          speed_limit=10.0))
        polygons.append(MapPolygon(name, "LANE", np.array([[0.0, y - 1.7], [3.0, y - 1.7], [3.0, y + 1.7],
                                                            [0.0, y + 1.7]])))
    graph = LaneGraph(MapData(polygons=polygons, lanes=lanes, route=np.zeros((0, 2)), route_lane_ids=[]))
    xy = np.array([[1.5, 0.0], [1.5, WIDTH]])
    assert build_route(graph, xy, np.zeros(2), np.full(2, 5.0), 0) is None
