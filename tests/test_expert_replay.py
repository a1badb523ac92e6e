"""Replaying the logged expert scores NC = DAC = 1, as NAVSIM's human row does, and the source fixes behind it.

- Traffic windows (data_prep.commonroad_windows): overlapping CommonRoad files are one window with clock offsets,
  each vehicle-moment is sampled once, the split keeps a window together.
- Lanelet maps (data_prep.lanelets): strips between drivable areas narrower than GAP_M are drivable; a recording
  that runs past a dead end of the map is told apart from a box overhanging the road's side.
- The highway-env expert slows for bends (CurveSpeedIDMVehicle).
- The invariant itself on real NGSIM windows (ngsim_dir) and on highway-env episodes of the four road types, with
  the samples it cannot hold for excluded by rules computed from the recording alone (see REPLAY_RULES).
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from data_prep import commonroad as cr
from data_prep import highway_env as he
from data_prep.builder import box_corners, build_sample
from data_prep.commonroad_windows import traffic_windows
from data_prep.commonroad_xml import XmlObstacle, XmlTraffic, read_scenario
from data_prep.lanelets import GAP_M, lanelet_map, map_extent
from data_prep.skips import SkipReport
from pipeline.config import load_config
from pipeline.pdms import Scorer
from pipeline.scene import DRIVABLE_POLYGON_TYPES, LANE_POLYGON_TYPES


# --- small CommonRoad files --------------------------------------------------------------------------
def _points(ps) -> str:
    return "".join(f"<point><x>{x}</x><y>{y}</y></point>" for x, y in ps)


def lanelet_xml(lid: str, x0: float, x1: float, y_right: float, y_left: float, succ=(), pred=(),
                shift=(0.0, 0.0)) -> str:
    dx, dy = shift
    left = [(x0 + dx, y_left + dy), (x1 + dx, y_left + dy)]
    right = [(x0 + dx, y_right + dy), (x1 + dx, y_right + dy)]
    links = "".join(f'<predecessor ref="{p}"/>' for p in pred) + "".join(f'<successor ref="{s}"/>' for s in succ)
    bounds = f"<leftBound>{_points(left)}</leftBound><rightBound>{_points(right)}</rightBound>"
    return f'<lanelet id="{lid}">{bounds}{links}</lanelet>'


def vehicle_xml(oid: str, xy, length=4.5, width=1.8, first_step=0) -> str:
    def state(tag, t, x, y):
        return (f"<{tag}><position><point><x>{x}</x><y>{y}</y></point></position><orientation><exact>0.0</exact>"
                f"</orientation><time><exact>{t}</exact></time></{tag}>")
    states = [state("initialState" if k == 0 else "state", first_step + k, x, y) for k, (x, y) in enumerate(xy)]
    return (f'<obstacle id="{oid}"><role>dynamic</role><type>car</type><shape><rectangle><length>{length}</length>'
            f"<width>{width}</width></rectangle></shape>{states[0]}<trajectory>{''.join(states[1:])}</trajectory>"
            f"</obstacle>")


def scenario_xml(body: str, name: str) -> str:
    return (f'<?xml version="1.0" encoding="utf-8"?>\n<commonRoad commonRoadVersion="2018b" benchmarkID="{name}" '
            f'timeStepSize="0.1">{body}</commonRoad>\n')


def cfg_for(root, *extra):
    return load_config([f"data.root={root}", "data.source=commonroad", "data.render.enabled=false", *extra], path=None)


# --- traffic windows ---------------------------------------------------------------------------------
def traffic(path: str, shift=(0.0, 0.0), vehicles=(), signature=None) -> XmlTraffic:
    """A file of one map (anchors of lanelets 1 and 2) re-centred by `shift`, with (id, first step, xy) vehicles
    given in the un-shifted frame."""
    shift = np.asarray(shift)
    anchors = {"1": np.array([0.0, 3.5]) - shift, "2": np.array([0.0, 7.0]) - shift}
    obstacles = [XmlObstacle(vid, "car", 4.5, 1.8, False, first + np.arange(len(xy)), np.asarray(xy) - shift,
                             np.zeros(len(xy))) for vid, first, xy in vehicles]
    return XmlTraffic(path, signature or path, anchors, obstacles)


def drive(n: int, x0: float = 0.0, speed: float = 10.0, y: float = 1.75) -> np.ndarray:
    return np.stack([x0 + speed * 0.1 * np.arange(n), np.full(n, y)], axis=1)


def test_files_with_the_same_vehicles_on_a_shifted_clock_are_one_window():
    moving = drive(60)
    a = traffic("a", vehicles=[("7", 0, moving), ("8", 0, np.tile([50.0, 5.0], (60, 1)))])
    # b: the same map re-centred, its clock starting 2.0 s (20 steps) later.
    b = traffic("b", shift=(30.0, -4.0), vehicles=[("7", 0, moving[20:]), ("9", 0, drive(40, x0=80.0))])
    (window,) = traffic_windows([a, b])
    assert [(f.path, f.offset, f.duplicate) for f in window] == [("a", 0, False), ("b", 20, False)]
    # The same files with b first: b's clock starts later, so a still sits at 0 on the window's clock.
    (window,) = traffic_windows([b, a])
    assert {f.path: f.offset for f in window} == {"a": 0, "b": 20}


def test_standing_vehicles_recycled_ids_and_other_maps_do_not_link_files():
    standing = np.tile([50.0, 5.0], (60, 1))
    a = traffic("a", vehicles=[("7", 0, drive(60)), ("8", 0, standing)])
    only_standing = traffic("b", vehicles=[("8", 0, standing)])  # matches at any clock offset: proves nothing
    recycled = traffic("c", vehicles=[("7", 0, drive(60, y=5.25))])  # same id, another path
    other_map = traffic("d", vehicles=[("7", 0, drive(60))])
    other_map.anchors["2"] = other_map.anchors["2"] + 0.5  # not the same network re-centred
    assert len(traffic_windows([a, only_standing, recycled, other_map])) == 4


def test_identical_traffic_is_marked_duplicate():
    a = traffic("a", vehicles=[("7", 0, drive(60))], signature="s")
    b = traffic("b", vehicles=[("7", 0, drive(60))], signature="s")
    (window,) = traffic_windows([a, b])
    assert [(f.offset, f.duplicate) for f in window] == [(0, False), (0, True)]


ROAD = lanelet_xml("1", 0, 300, 0, 3.5) + lanelet_xml("2", 0, 300, 3.5, 7.0)


def overlapping_folder(root, name_b="USA_AAA-1_2_T-1"):
    """USA_AAA-1_1: vehicle 10 for 9 s. name_b: the same vehicle from 2.0 s on, the map re-centred by (+50, -20)."""
    root.mkdir()
    xy = drive(90, x0=5.0)
    (root / "USA_AAA-1_1_T-1.xml").write_text(scenario_xml(ROAD + vehicle_xml("10", xy), "USA_AAA-1_1_T-1"))
    road_b = lanelet_xml("1", 0, 300, 0, 3.5, shift=(50, -20)) + lanelet_xml("2", 0, 300, 3.5, 7.0, shift=(50, -20))
    (root / f"{name_b}.xml").write_text(scenario_xml(road_b + vehicle_xml("10", xy[20:] + [50, -20]), name_b))
    return root


def test_a_vehicle_moment_is_sampled_once_on_the_window_clock(tmp_path):
    cfg = cfg_for(overlapping_folder(tmp_path / "cr"))
    (unit,) = cr.work_units(cfg)
    assert unit.window == "USA_AAA-1_1_T-1" and [o for _, o in unit.clocks] == [0, 20]
    report = SkipReport("raise")
    samples = list(cr.unit_samples(unit, cfg, report))
    # t0 = 1.5 ... 4.5 s needs the track over t0 - 1.5 ... t0 + 4 s; the second file holds 3.5 ... 4.5 s again
    # (window clock), with as many frames after t0: the first file's samples are kept.
    assert [s.meta["t0"] for s in samples] == [1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5]
    assert {s.meta["file"] for s in samples} == {"USA_AAA-1_1_T-1"} and len({s.key for s in samples}) == 7
    assert report.counts == {"duplicate_sample": 3}


def test_overlapping_files_never_straddle_the_split(tmp_path):
    root = overlapping_folder(tmp_path / "cr")
    for k in range(2, 6):  # more windows of the location (other vehicles), so that a fraction of them is test
        (root / f"USA_AAA-{k}_1_T-1.xml").write_text(
            scenario_xml(ROAD + vehicle_xml(str(100 + k), drive(70, x0=5.0 + 20 * k)), f"USA_AAA-{k}_1_T-1"))
    cfg = cfg_for(root, "data.commonroad.test_window_fraction=0.5", "data.commonroad.test_locations=[]")
    units = cr.work_units(cfg)
    assert sorted(len(u.files) for u in units) == [1, 1, 1, 1, 2] and {u.split for u in units} == {"train", "test"}


# --- lanelet maps ------------------------------------------------------------------------------------
def drivable(m) -> shapely.Geometry:
    return shapely.union_all([shapely.Polygon(p.exterior) for p in m.polygons if p.type in DRIVABLE_POLYGON_TYPES])


@pytest.mark.parametrize("gap, filled", [(0.4, True), (0.9, True), (1.5, False)])
def test_strips_between_roadblocks_narrower_than_gap_m_are_drivable(tmp_path, gap, filled):
    # A main lane and a ramp lane beside it, not linked as neighbours: two roadblocks with a strip between them.
    body = lanelet_xml("1", 0, 100, 0, 3.5) + lanelet_xml("2", 0, 100, 3.5 + gap, 7.0 + gap)
    m = lanelet_map(read_scenario(_write(tmp_path / "x.xml", scenario_xml(body, "USA_X-1_1_T-1"))))
    area = drivable(m)
    assert shapely.contains_xy(area, 50.0, 3.5 + gap / 2) == filled == (gap < GAP_M)
    lanelets = shapely.union_all([shapely.box(0, 0, 100, 3.5), shapely.box(0, 3.5 + gap, 100, 7.0 + gap)])
    assert shapely.difference(lanelets, area).area < 1e-6  # every lanelet stays drivable
    assert area.area == pytest.approx(lanelets.area + (100 * gap if filled else 0.0), rel=1e-4)


def test_running_past_a_dead_end_is_told_from_overhanging_the_side(tmp_path):
    body = lanelet_xml("1", 0, 100, 0, 3.5, succ=["2"]) + lanelet_xml("2", 100, 200, 0, 3.5, pred=["1"])
    extent = map_extent(read_scenario(_write(tmp_path / "x.xml", scenario_xml(body, "USA_X-1_1_T-1"))))
    box = lambda x, y: box_corners(np.array([[x, y, 0.0]]), 4.5, 1.8)  # noqa: E731
    assert not extent.runs_off(box(100.0, 1.75))  # across the join of two lanelets: on the map
    assert extent.runs_off(box(198.5, 1.75))  # its front past the end of lanelet 2
    assert not extent.runs_off(box(50.0, 3.0))  # overhanging the left edge: not the map's end
    assert extent.runs_off(box(1.0, 1.75))  # its rear before the start of lanelet 1


def _write(path, text):
    path.write_text(text)
    return path


# --- the invariant: replaying the logged expert scores NC = DAC = 1 --------------------------------------
# A replay can only leave the road, or touch another object, where the replayed box strays from the recorded box
# by more than the recorded box's clearance (to the edge of the source's lane surface, or to the nearest other
# recorded box): a box whose corners each lie within d of a shape stays within d of it. So a sample is excluded
# from the invariant only by one of these rules, computed from the recording and the tracker, never from the
# scores:
#   off_lanes      the recorded ego box leaves the lane surface (NGSIM: lateral recording noise against the
#                  OSM-drawn lane lines, the box overhanging the outer lane's edge),
#   contact        the recorded ego box touches another recorded box (NGSIM: two recorded cars overlapping),
#   tracker_lanes  a corner of NAVSIM's LQR + bicycle replay strays from the area the recorded box sweeps by as
#                  much as the nearest point of that area is from the lane surface's edge (the tracker starts with
#                  zero steering: on a 24 m arc at 8 m/s it drifts 1.1 m outwards),
#   tracker_contact  the replayed box strays from the recorded box of the same instant by more than the recorded
#                  clearance to the nearest other recorded box then.
# Everywhere else NC = DAC = 1 must hold: a failure there is the map's (drivable polygons not covering the
# lanes), the builder's (agents or frames out of step with the recording) or the footprint convention's.
REPLAY_RULES = ("off_lanes", "contact", "tracker_lanes", "tracker_contact")
LANE_SLIVER_M = 0.1  # the lane surface closes the float-level slivers between neighbouring lanes' bounds


def _to_global(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    c, s = np.cos(origin[2]), np.sin(origin[2])
    return points @ np.array([[c, s], [-s, c]]) + origin[:2]


def replay_exclusions(sample, track, others, t0: int, lanes: shapely.Geometry) -> set[str]:
    """The REPLAY_RULES a sample meets. track: the ego's recorded Track, others: every other Track of the
    scene, t0: index of the sample's t0 on their timeline, lanes: the lane surface (global frame)."""
    from data_prep.builder import rear_axle_states
    from pipeline.pdms.geometry import ego_footprint
    from pipeline.pdms.sample_scene import initial_state
    from pipeline.pdms.simulation import simulate
    from pipeline.pdms.trajectory import plan_to_reference

    ego = sample.ego_params
    frames = np.arange(t0, t0 + 41)
    recorded = box_corners(track.states[frames], track.length, track.width)  # (41, 4, 2), global
    origin = rear_axle_states(track.states[t0 - 1 : t0 + 2], ego.rear_axle_to_center, 0.1)[1, :3]
    state0 = initial_state(sample)
    reference = plan_to_reference(sample.expert[None].astype(np.float64), state0[:3], 0)
    replay, _ = ego_footprint(simulate(reference, state0, ego.wheel_base)[0], ego.length, ego.width,
                              ego.rear_axle_to_center)
    replay = _to_global(replay, origin)
    stray = np.linalg.norm(replay - recorded, axis=-1).max(axis=-1)  # (41,) from the box of the same instant
    assert stray[0] < 0.01, f"{sample.key}: the replay starts {stray[0]:.3f} m off the recorded box"

    boxes = shapely.polygons(recorded)
    swept = shapely.union_all(boxes)
    rules = set()
    if not shapely.contains_properly(lanes, swept):
        rules.add("off_lanes")
    else:  # a replayed corner p off the road is at least as far from the sweep as its nearest point q there is
        # from the road's edge: the segment q-p crosses that edge
        corners = shapely.points(replay.reshape(-1, 2))
        astray = shapely.distance(swept, corners) > 0
        nearest = shapely.get_point(shapely.shortest_line(swept, corners[astray]), 0)
        if np.any(shapely.distance(swept, corners[astray]) >= shapely.distance(shapely.boundary(lanes), nearest)):
            rules.add("tracker_lanes")
    clearance = np.full(41, np.inf)
    for other in others:
        seen = other.valid[frames]
        if seen.any():
            theirs = shapely.polygons(box_corners(other.states[frames[seen]], other.length, other.width))
            clearance[seen] = np.minimum(clearance[seen], shapely.distance(boxes[seen], theirs))
    if np.any(clearance <= 0):
        rules.add("contact")
    elif np.any(stray >= clearance):
        rules.add("tracker_contact")
    return rules


def road_surface(map_data, types) -> shapely.Geometry:
    """The union of the scene's polygons of the given types (global frame)."""
    surface = shapely.union_all([shapely.Polygon(p.exterior) for p in map_data.polygons if p.type in types])
    surface = surface.buffer(LANE_SLIVER_M, join_style="mitre").buffer(-LANE_SLIVER_M, join_style="mitre")
    shapely.prepare(surface)
    return surface


def check_invariant(cases, surface_types) -> tuple[int, dict[str, int]]:
    """cases: (sample, scene, ego index, t0 index); surface_types: the scene's polygons that make the road the
    recording is held to -> (samples the invariant held on, counts per rule)."""
    scorer = Scorer()
    held, excluded = 0, dict.fromkeys(REPLAY_RULES, 0)
    surfaces: dict[int, shapely.Geometry] = {}
    for sample, scene, ego, t0 in cases:
        lanes = surfaces.setdefault(id(scene), road_surface(scene.map, surface_types))
        rules = replay_exclusions(sample, scene.tracks[ego], [t for i, t in enumerate(scene.tracks) if i != ego],
                                  t0, lanes)
        for r in rules:
            excluded[r] += 1
        score = scorer.score(sample, sample.expert[None].astype(np.float64))
        if not rules & {"off_lanes", "tracker_lanes"}:
            assert score["dac"][0] == 1, f"{sample.key}: DAC 0 where the replay keeps to the lanes"
        if not rules & {"contact", "tracker_contact"}:
            assert score["nc"][0] == 1, f"{sample.key}: NC {score['nc'][0]} where the replay touches no one"
        held += not rules
    return held, excluded


# Real NGSIM windows of each location with few vehicles, so that the test runs in seconds (about 100 samples).
NGSIM_WINDOWS = ("USA_US101-14_1_T-1", "USA_Lanker-1_2_T-1", "USA_Peach-4_3_T-1", "USA_Peach-4_4_T-1")


def test_expert_replay_on_real_ngsim_windows(ngsim_dir, tmp_path):
    root = tmp_path / "ngsim"
    root.mkdir()
    for name in NGSIM_WINDOWS:
        (root / f"{name}.xml").symlink_to(ngsim_dir / f"{name}.xml")
    cfg = cfg_for(root)
    cases, per_location = [], {}
    for unit in cr.work_units(cfg):
        scenes = {}
        for path, offset in unit.recordings:
            scn = read_scenario(path)
            scenes[scn.benchmark_id] = (cr.scene_from_scenario(scn, cfg.data.commonroad, unit.window, unit.location),
                                        offset)
        for s in cr.unit_samples(unit, cfg, SkipReport("raise")):
            scene, offset = scenes[s.meta["file"]]
            ego = [t.token for t in scene.tracks].index(s.meta["ego_id"])
            cases.append((s, scene, ego, round(s.meta["t0"] / scene.dt) - offset))
            per_location[unit.location] = per_location.get(unit.location, 0) + 1
    assert set(per_location) == {"USA_US101", "USA_Lanker", "USA_Peach"} and len(cases) > 60
    held, excluded = check_invariant(cases, LANE_POLYGON_TYPES)  # the lanelets themselves
    assert held >= 0.6 * len(cases), (held, excluded, len(cases))


HIGHWAY_ENVS = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")


@pytest.mark.parametrize("env_id", HIGHWAY_ENVS)
def test_expert_replay_on_highway_env(env_id):
    cfg = load_config(["data.highway_env.episode_seconds=14", "data.highway_env.episodes_per_env=1",
                       "data.highway_env.test_episodes_per_env=0", "data.render.enabled=false"], path=None)
    (unit,) = [u for u in he.work_units(cfg) if u.env_id == env_id]
    rec = he.record_episode(unit, cfg.data.highway_env)
    cases = [(build_sample(rec.scene, 0, t0, ego_params=he.EGO_PARAMS), rec.scene, 0, t0)
             for t0, reason in he.windows(rec, cfg.data.highway_env) if reason is None]
    assert len(cases) >= 5
    # highway-env's road is its lanes; where a 5 m car turns off its 4 m lane the source's junction polygons
    # hold it (its windows are kept only where the recorded footprint is on them): the road is those polygons.
    held, excluded = check_invariant(cases, DRIVABLE_POLYGON_TYPES)
    assert held >= 1, excluded
    if env_id in ("highway-v0", "merge-v0"):  # straight roads: nothing to exclude
        assert held == len(cases), excluded


# --- NGSIM headings ----------------------------------------------------------------------------------
def test_heading_holds_while_a_car_stands_whatever_its_recorded_orientation():
    rng = np.random.default_rng(0)
    xy = np.array([3.0, 4.0]) + rng.normal(0.0, 0.01, (60, 2))  # standing, positions jittering by 1 cm
    heading = cr.rear_axle_heading(0.5, xy, 0.1, 1.3, 9, 2)
    np.testing.assert_allclose(heading, 0.5, atol=1e-3)


def test_heading_follows_the_path_with_the_rear_axle_not_slipping():
    # A car on a circle of radius R at 5 m/s: its rear axle, d behind the centre, runs on the circle of radius
    # sqrt(R^2 - d^2) with the heading as tangent, i.e. the heading lags the centre's course by asin(d / R).
    R, d, v = 12.0, 1.3, 5.0
    a = v * 0.1 * np.arange(120) / R
    xy = np.stack([R * np.sin(a), R * (1 - np.cos(a))], axis=1)
    heading = cr.rear_axle_heading(0.4, xy, 0.1, d, 9, 2)  # starting 0.4 rad off
    course = a
    settled = slice(30, -10)  # 15 m of travel forget the start
    lag = np.angle(np.exp(1j * (course[settled] - heading[settled])))
    np.testing.assert_allclose(lag, np.arcsin(d / R), atol=0.01)  # 0.1 s steps of 0.5 m: a few mrad
    rear = xy - d * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    np.testing.assert_allclose(np.hypot(rear[settled, 0], rear[settled, 1] - R), np.sqrt(R**2 - d**2), atol=0.02)


# --- the highway-env expert slows for bends -----------------------------------------------------------
def test_the_expert_plans_its_speed_for_the_bend_ahead():
    from highway_env.road.lane import CircularLane, StraightLane
    from highway_env.road.road import Road, RoadNetwork

    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0.0, 0.0], [100.0, 0.0]))
    net.add_lane("b", "c", CircularLane([100.0, 20.0], 20.0, -np.pi / 2, 0.0))  # 20 m radius, turning left
    road = Road(net)

    def expert_at(s: float, lane=("a", "b", 0)):
        v = he.CurveSpeedIDMVehicle(road, net.get_lane(lane).position(s, 0.0), speed=15.0, target_lane_index=lane,
                                    target_speed=15.0, route=[("a", "b", 0), ("b", "c", 0)])
        return v.curve_speed()

    bend = np.sqrt(he.CURVE_LAT_ACCEL_MPS2 * 20.0)
    assert expert_at(30.0) == np.inf  # the bend is 70 m ahead, beyond the preview
    # 20 m before the bend: the speed from which it slows at CURVE_BRAKE_MPS2 to the bend's speed there.
    assert expert_at(80.0) == pytest.approx(np.sqrt(bend**2 + 2 * he.CURVE_BRAKE_MPS2 * 20.0), rel=1e-6)
    assert expert_at(10.0, ("b", "c", 0)) == pytest.approx(bend, rel=1e-6)


def test_the_expert_turns_at_the_intersection_without_9_mps2_of_lateral_acceleration():
    cfg = load_config(["data.highway_env.episode_seconds=14", "data.highway_env.episodes_per_env=1",
                       "data.highway_env.test_episodes_per_env=0", "data.render.enabled=false"], path=None)
    (unit,) = [u for u in he.work_units(cfg) if u.env_id == "intersection-v0"]
    ego = he.record_episode(unit, cfg.data.highway_env).scene.tracks[0]
    yaw_rate = np.gradient(np.unwrap(ego.states[:, 2]), 0.1)
    speed = np.hypot(ego.states[:, 3], ego.states[:, 4])
    assert np.abs(yaw_rate).max() > 0.3  # this episode's expert turns (highway-env's IDM took it at 10.5 m/s^2)
    assert np.abs(speed * yaw_rate).max() < 1.7 * he.CURVE_LAT_ACCEL_MPS2  # the IDM follows its target with lag
