"""The highway_env source: determinism, the four road types, expert on the road, map conversion, splits."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from data_prep import highway_env as he
from data_prep.highway_map import road_map
from data_prep.skips import SkipReport
from pipeline.config import load_config
from pipeline.errors import ConfigError
from pipeline.scene import DRIVABLE_POLYGON_TYPES, LANE_POLYGON_TYPES

ENVS = ["highway-v0", "merge-v0", "roundabout-v0", "intersection-v0"]
# 8 s episodes: windows at t0 = 1.5, 2.0, 2.5, 3.0 s (1.5 s history, 5 s of agent future inside the episode).
FAST = ["data.highway_env.episode_seconds=8", "data.highway_env.episodes_per_env=3",
        "data.highway_env.test_episodes_per_env=1", "data.render.enabled=false"]


def config(*extra):
    return load_config(FAST + list(extra), path=None)


@pytest.fixture(scope="module")
def cfg():
    return config()


@pytest.fixture(scope="module")
def samples(cfg):
    """First episode of each environment and the test episode of merge-v0 -> {unit: samples}."""
    units = he.work_units(cfg)
    chosen = [u for u in units if u.index == 0] + [u for u in units if u.env_id == "merge-v0" and u.split == "test"]
    return {u: list(he.unit_samples(u, cfg, SkipReport())) for u in chosen}


def raw_network(env_id: str):
    env = he.make_env(env_id)
    env.reset(seed=0)
    return env.road.network


def same_sample(a, b) -> bool:
    arrays = ("ego_history", "expert")
    agent = ("types", "size", "states", "valid")
    return (
        all(np.array_equal(getattr(a, k), getattr(b, k)) for k in arrays)
        and all(np.array_equal(getattr(a.agents, k), getattr(b.agents, k)) for k in agent)
        and a.agents.tokens == b.agents.tokens
        and a.meta == b.meta and a.command == b.command and a.instruction == b.instruction
        and [p.id for p in a.map.polygons] == [p.id for p in b.map.polygons]
        and all(np.array_equal(p.exterior, q.exterior) for p, q in zip(a.map.polygons, b.map.polygons))
        and np.array_equal(a.map.route, b.map.route)
    )


def test_work_units_split_by_episode():
    cfg = config("data.highway_env.episodes_per_env=5", "data.highway_env.test_episodes_per_env=2")
    units = he.work_units(cfg)
    assert len(units) == 4 * 5 and units == he.work_units(cfg)
    for env_id in ENVS:
        mine = [u for u in units if u.env_id == env_id]
        assert [u.split for u in mine] == ["train"] * 3 + ["test"] * 2  # the last episodes are test
        assert len({u.seed for u in mine}) == 5
    train = {u.log for u in units if u.split == "train"}
    test = {u.log for u in units if u.split == "test"}
    assert train and test and not train & test


def test_samples_of_an_episode_share_its_split_and_log(samples):
    for unit, got in samples.items():
        assert got, unit
        assert {s.meta["split"] for s in got} == {unit.split}
        assert {s.meta["log"] for s in got} == {unit.log}
    train = {s.meta["log"] for got in samples.values() for s in got if s.meta["split"] == "train"}
    test = {s.meta["log"] for got in samples.values() for s in got if s.meta["split"] == "test"}
    assert train and test and not train & test


def test_four_road_types_produce_samples_with_their_map_layers(samples):
    for unit, got in samples.items():
        assert len(got) == 4 or unit.env_id in ("roundabout-v0", "intersection-v0")  # those may skip a crash
        for s in got:
            kinds = {p.type for p in s.map.polygons}
            assert {"LANE", "ROADBLOCK"} <= kinds
            if unit.env_id in ("roundabout-v0", "intersection-v0"):
                assert {"LANE_CONNECTOR", "INTERSECTION"} <= kinds
            assert s.meta["source"] == "highway_env" and s.meta["location"] == unit.env_id
            assert s.meta["ego"] == {"length": 5.0, "width": 2.0, "rear_axle_to_center": 2.5, "wheel_base": 5.0,
                                     "height": 1.5}
            assert s.cameras is None  # rendering is off in this config
            assert s.ego_history.shape == (4, 7) and s.expert.shape == (8, 3)
    assert {u.env_id for u, got in samples.items() if got} == set(ENVS)


def test_same_seed_gives_identical_samples_even_after_other_environments(cfg, samples):
    merge = next(u for u in samples if u.env_id == "merge-v0" and u.index == 0)
    # intersection-v0 rewrites IDMVehicle class attributes; an episode run after it must not change.
    list(he.unit_samples(next(u for u in samples if u.env_id == "intersection-v0"), cfg, SkipReport()))
    again = list(he.unit_samples(merge, cfg, SkipReport()))
    assert len(again) == len(samples[merge]) and all(map(same_sample, again, samples[merge]))
    other = next(u for u in he.work_units(cfg) if u.env_id == "merge-v0" and u.index == 1)
    assert not same_sample(list(he.unit_samples(other, cfg, SkipReport()))[0], samples[merge][0])


def test_expert_footprint_stays_inside_the_drivable_polygons(samples):
    for got in samples.values():
        for s in got:
            drivable = shapely.union_all([shapely.Polygon(p.exterior)
                                          for p in s.map.polygons_of(DRIVABLE_POLYGON_TYPES)])
            poses = np.concatenate([s.ego_history[:, :3], s.expert])  # rear axle, sample frame
            ego = s.ego_params
            c, si = np.cos(poses[:, 2]), np.sin(poses[:, 2])
            centre = poses[:, :2] + ego.rear_axle_to_center * np.stack([c, si], 1)
            for lon, lat in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
                dx, dy = lon * ego.length / 2, lat * ego.width / 2
                x, y = centre[:, 0] + c * dx - si * dy, centre[:, 1] + si * dx + c * dy
                assert shapely.contains_xy(drivable, x, y).all(), s.key


def test_map_has_lanes_with_polygons_and_a_route(samples):
    for got in samples.values():
        for s in got:
            lane_ids = {ln.id for ln in s.map.lanes}
            polygon_ids = {p.id for p in s.map.polygons_of(LANE_POLYGON_TYPES)}
            assert lane_ids and lane_ids == polygon_ids
            assert s.map.polygons_of(DRIVABLE_POLYGON_TYPES)
            for ln in s.map.lanes:
                assert set(ln.successors) <= lane_ids and {ln.left, ln.right} - {None} <= lane_ids
                assert ln.speed_limit is not None and ln.speed_limit > 0
            assert len(s.map.route) >= 2 and set(s.map.route_lane_ids) <= lane_ids


def test_other_vehicles_are_observed_only_on_the_road(cfg):
    unit = next(u for u in he.work_units(cfg) if u.env_id == "intersection-v0")
    rec = he.record_episode(unit, cfg.data.highway_env)
    drivable = he.drivable_area(rec.scene.map)
    assert rec.scene.tracks[0].token == "ego" and rec.scene.tracks[0].valid.all()
    for t in rec.scene.tracks[1:]:
        xy = t.states[t.valid, :2]
        assert shapely.contains_xy(drivable, xy[:, 0], xy[:, 1]).all(), t.token
        assert np.isfinite(t.states).all() and (t.states[~t.valid] == 0).all()


def test_windows_skip_a_crashed_or_off_road_ego(cfg):
    hcfg = cfg.data.highway_env
    unit = next(u for u in he.work_units(cfg) if u.env_id == "merge-v0")
    rec = he.record_episode(unit, hcfg)
    assert [w for w in he.windows(rec, hcfg)] == [(15, None), (20, None), (25, None), (30, None)]
    # A window covers frames t0 - 15 ... t0 + 40: an event at frame 62 touches the windows with t0 >= 22.
    rec.ego_crashed[62] = True
    assert [r for _, r in he.windows(rec, hcfg)] == [None, None, "highway_env: ego crashed", "highway_env: ego crashed"]
    rec.ego_crashed[:] = False
    rec.scene.tracks[0].states[62:, 1] += 50.0  # the ego leaves the road
    off = "highway_env: ego left the drivable area"
    assert [r for _, r in he.windows(rec, hcfg)] == [None, None, off, off]


def test_rendered_cameras_have_the_contract_shape(cfg):
    cfg = config("data.render.enabled=true", "data.highway_env.episode_seconds=6.6")
    unit = next(u for u in he.work_units(cfg) if u.env_id == "merge-v0")
    got = list(he.unit_samples(unit, cfg, SkipReport()))
    assert len(got) == 1  # 66 frames: one window, t0 = 15
    assert got[0].cameras.shape == (2, 3, 64, 128, 3) and got[0].cameras.dtype == np.uint8
    assert got[0].cameras.std() > 10  # not a blank image


@pytest.mark.parametrize(
    "override, key",
    [
        ("data.highway_env.test_episodes_per_env=4", "test_episodes_per_env"),
        ("data.highway_env.episode_seconds=6", "episode_seconds"),
        ("data.highway_env.envs=[nope-v0]", "envs"),
        ("data.highway_env.envs=[CartPole-v1]", "envs"),
    ],
)
def test_bad_config_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key):
        he.work_units(config(override))


def test_highway_map_is_mirrored_into_a_right_handed_frame():
    # highway-v0: lane i of highway-env sits at y = 4 i on its screen (y down): in the project frame at y = -4 i,
    # lane 1 to the right of lane 0 (lane 0 is highway-env's leftmost lane).
    window = shapely.box(0, -20, 100, 5)
    m = road_map(raw_network("highway-v0"), "highway-v0", max_lane_length_m=50.0, window=window)
    lanes = {ln.id: ln for ln in m.lanes}
    first = [lanes[f"0>1#{i}:0"] for i in range(4)]
    assert [float(ln.centerline[0, 1]) for ln in first] == [0.0, -4.0, -8.0, -12.0]
    assert first[0].right == first[1].id and first[1].left == first[0].id and first[0].left is None
    assert first[0].successors == ["0>1#0:1"] and first[0].speed_limit == 30.0
    block = next(p for p in m.polygons if p.id == "0>1:0")
    assert block.type == "ROADBLOCK" and shapely.Polygon(block.exterior).area == pytest.approx(4 * 4.0 * 50.0)
    assert all(np.ptp(ln.centerline[:, 0]) <= 50.0 + 1e-6 for ln in m.lanes)


def test_intersection_turns_and_junction_layers():
    m = road_map(raw_network("intersection-v0"), "intersection-v0")
    lanes = {ln.id: ln for ln in m.lanes}
    kinds = {p.id: p.type for p in m.polygons}
    connectors = [i for i, k in kinds.items() if k == "LANE_CONNECTOR"]
    assert len(connectors) == 12 and sum(k == "INTERSECTION" for k in kinds.values()) == 1
    assert sorted(lanes["o0>ir0#0:1"].successors) == ["ir0>il1#0", "ir0>il2#0", "ir0>il3#0"]  # 100 m: 2 pieces

    def turn(lane_id):  # heading change along the lane, left positive
        c = lanes[lane_id].centerline
        a, b = c[1] - c[0], c[-1] - c[-2]
        return np.degrees(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b))

    # highway-env names ir0 -> il3 its right turn (small radius) and ir0 -> il1 its left turn. Quarter circles:
    # the end chords of a 2 m sampling are off by half a segment's angle each, hence the tolerance.
    assert turn("ir0>il3#0") == pytest.approx(-90, abs=15) and turn("ir0>il1#0") == pytest.approx(90, abs=15)
    assert turn("ir0>il2#0") == pytest.approx(0, abs=1)
    junction = shapely.Polygon(next(p.exterior for p in m.polygons if p.type == "INTERSECTION"))
    for c in connectors:
        assert junction.buffer(1e-3).contains(shapely.Polygon(next(p.exterior for p in m.polygons if p.id == c)))


def test_roundabout_circulates_counter_clockwise_and_its_junctions_connect():
    m = road_map(raw_network("roundabout-v0"), "roundabout-v0")
    lanes = {ln.id: ln for ln in m.lanes}
    ring = [ln for i, ln in lanes.items() if i.split("#")[0] in ("se>ex", "ex>ee", "ee>nx", "nx>ne")]
    for ln in ring:  # angular momentum about the centre (0, 0): positive = counter-clockwise
        c = ln.centerline.astype(np.float64)
        d = np.diff(c, axis=0)
        assert (c[:-1, 0] * d[:, 1] - c[:-1, 1] * d[:, 0] > 0).all()
    assert lanes["se>ex#0"].right == "se>ex#1" and lanes["se>ex#1"].left == "se>ex#0"  # inner lane on the left
    assert sum(p.type == "INTERSECTION" for p in m.polygons) == 8
    # The entry's (bridged) centreline ends where its successor ring lane starts.
    entry = lanes["ses>se#0"]
    (successor,) = entry.successors
    np.testing.assert_allclose(entry.centerline[-1], lanes[successor].centerline[0], atol=1e-4)


@pytest.mark.parametrize("env_id", ENVS)
def test_every_map_polygon_is_valid_and_lanes_lie_in_the_drivable_area(env_id):
    m = road_map(raw_network(env_id), env_id, window=shapely.box(-300, -300, 600, 300))
    shapes = {p.id: shapely.Polygon(p.exterior) for p in m.polygons}
    assert all(shapely.is_valid(list(shapes.values())))
    drivable = shapely.union_all([shapes[p.id] for p in m.polygons_of(DRIVABLE_POLYGON_TYPES)]).buffer(1e-3)
    for ln in m.lanes:
        assert drivable.contains(shapes[ln.id]), ln.id  # every lane and connector is drivable
        assert drivable.contains(shapely.LineString(ln.centerline))
