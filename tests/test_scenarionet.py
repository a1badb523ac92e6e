"""The scenarionet source on databases written by hand in ScenarioNet's layout (data_prep/scenarionet_synthetic.py).

Expected values come from the fixture's road description (module docstring there), not from the code under test.
"""

from __future__ import annotations

import pickle
import re

import numpy as np
import pytest
import shapely

from data_prep import scenarionet, shards, sources
from data_prep import scenarionet_synthetic as fx
from data_prep.builder import ego_params_from_box
from data_prep.scenarionet_map import scenario_map
from data_prep.skips import SkipReport
from pipeline.config import ScenarioNetConfig, load_config
from pipeline.errors import DataError
from pipeline.scene import AGENT_TYPES
from stages.prepare import prepare

W, H = 32, 16


def config(root, *overrides):
    return load_config(["data.source=scenarionet", f"data.root={root}", "data.render.enabled=false", *overrides],
                       path=None)


def run(root, *overrides, on_error="raise"):
    cfg = config(root, *overrides)
    report = SkipReport(on_error)
    samples = [s for unit in scenarionet.work_units(cfg) for s in scenarionet.unit_samples(unit, cfg, report)]
    return samples, report


def one_db(tmp_path, *scenarios):
    return fx.write_database(tmp_path / "db", list(scenarios) or [fx.scenario("s0")])


def polygons_at(map_data, xy, kinds):
    pt = shapely.Point(xy)
    return [p.id for p in map_data.polygons if p.type in kinds and shapely.Polygon(p.exterior).buffer(1e-6).covers(pt)]


# ------------------------------------------------------------------------------------------------ the samples

def test_source_is_registered():
    assert sources.get_source("scenarionet") is scenarionet


def test_samples_every_half_second_with_navsim_classes_route_and_command(tmp_path):
    samples, report = run(one_db(tmp_path))
    # 10 s at 10 Hz: t0 = 1.5 ... 6.0 s, every 0.5 s (history 1.5 s, expert 4 s)
    assert [s.meta["t0"] for s in samples] == pytest.approx(np.arange(1.5, 6.01, 0.5))
    s = samples[0]
    assert s.meta["source"] == "scenarionet" and s.meta["dataset"] == "nuscenes" and s.meta["ego_id"] == "ego"
    assert s.meta["location"] == "boston-seaport" and s.meta["split"] in ("train", "test")
    np.testing.assert_allclose(s.expert[:, 0], 5.0 * np.arange(1, 9), atol=1e-4)  # 10 m/s, straight
    np.testing.assert_allclose(s.expert[:, 1:], 0.0, atol=1e-4)
    np.testing.assert_allclose(s.ego_history[:, 3], 10.0, atol=1e-3)
    types = {tok: AGENT_TYPES[t] for tok, t in zip(s.agents.tokens, s.agents.types)}
    assert types == {"car": "VEHICLE", "ped": "PEDESTRIAN", "cone": "TRAFFIC_CONE"}
    assert s.command == 1 and s.map.route_lane_ids[:3] == ["in_r", "c_r", "out_r"]
    assert report.counts == {}


def test_cameras_are_rendered(tmp_path):
    samples, _ = run(one_db(tmp_path), "data.render.enabled=true", f"data.render.width={W}",
                     f"data.render.height={H}")
    assert samples[0].cameras.shape == (2, 3, H, W, 3) and samples[0].cameras.dtype == np.uint8


# ------------------------------------------------------------------------------------------------ the quirks

def test_swapped_ego_length_and_width_are_corrected_and_said(tmp_path):
    s = run(one_db(tmp_path, fx.scenario("s0", ego_size=(1.73, 4.08))))[0][0]
    assert s.meta["ego"]["length"] == pytest.approx(4.08) and s.meta["ego"]["width"] == pytest.approx(1.73)
    assert any("length/width swapped" in f for f in s.meta["fixes"])
    s = run(one_db(tmp_path, fx.scenario("s1", ego_size=(4.08, 1.73))))[0][0]
    assert not any("swapped" in f for f in s.meta["fixes"])


@pytest.mark.parametrize("dataset, at_rear_axle", [("nuscenes", True), ("waymo", False)])
def test_ego_position_at_the_rear_axle_is_a_per_dataset_setting(tmp_path, dataset, at_rear_axle):
    s = run(one_db(tmp_path, fx.scenario("s0", dataset=dataset)))[0][0]  # t0 = 1.5 s: ego given at x = -45
    d = ego_params_from_box(4.08, 1.73).rear_axle_to_center
    origin_x = -45.0 if at_rear_axle else -45.0 - d  # the sample's origin is the rear axle
    ped = s.agents.tokens.index("ped")
    np.testing.assert_allclose(s.agents.states[ped, 0, :2], [10.0 - origin_x, 8.0 - fx.EGO_Y], atol=1e-4)
    assert any("rear axle" in f for f in s.meta["fixes"]) == at_rear_axle


def test_dropped_can_messages_are_re_timed_from_the_poses(tmp_path):
    dropped = [101, 250, 251, 400]  # 4 messages: one step two long
    sd = fx.scenario("s0", ego=fx.can_ego_xy(dropped))
    samples, _ = run(one_db(tmp_path, sd))
    for s in samples:  # back on the agents' clock: exact constant speed again
        np.testing.assert_allclose(s.expert[:, 0], 5.0 * np.arange(1, 9), atol=1e-4)
        np.testing.assert_allclose(s.ego_history[:, 3], 10.0, atol=1e-3)
        assert "ego re-timed from its poses: 4 dropped CAN messages (0.08 s)" in s.meta["fixes"]
    assert len(samples) == 10  # the poses cover 10.08 s: the whole 10 s clock
    raw, _ = run(one_db(tmp_path, sd), "data.scenarionet.retime_ego=[]")
    spread = max(np.abs(s.expert[:, 0] - 5.0 * np.arange(1, 9)).max() for s in raw)
    assert spread > 0.15  # as exported, the ego runs ahead by 0.2 m per dropped message


def test_a_steady_acceleration_is_not_taken_for_dropped_messages(tmp_path):
    t = np.arange(fx.FRAMES) * fx.DT
    ego = np.column_stack([-60.0 + 2.0 * t + 1.5 * t**2, np.full(fx.FRAMES, fx.EGO_Y)])  # 2 -> 32 m/s
    samples, _ = run(one_db(tmp_path, fx.scenario("s0", ego=ego)))
    assert samples and not any("re-timed" in f for s in samples for f in s.meta["fixes"])


def test_junction_map_connectors_intersection_and_inferred_links():
    sn = ScenarioNetConfig()
    m, notes = scenario_map("f.pkl", fx.road(connector_exits=False), "nuscenes", sn)
    kinds = {p.id: p.type for p in m.polygons}
    assert kinds["in_r"] == kinds["out_l"] == "LANE" and kinds["c_r"] == kinds["c_l"] == "LANE_CONNECTOR"
    conn = next(p for p in m.polygons if p.id == "c_r")
    assert shapely.Polygon(conn.exterior).area == pytest.approx(20 * fx.LANE_W, rel=1e-3)  # width of its lanes
    # the junction's corners, on no lane, are drivable and INTERSECTION; the roads beside are ROADBLOCK
    assert polygons_at(m, (10, 8), {"INTERSECTION"}) and polygons_at(m, (10, -9), {"INTERSECTION"})
    assert polygons_at(m, (-50, 1), {"ROADBLOCK"}) and not polygons_at(m, (-50, 1), {"INTERSECTION"})
    assert not polygons_at(m, (-50, 6), {"ROADBLOCK", "INTERSECTION"})  # outside the outline
    lanes = {ln.id: ln for ln in m.lanes}
    assert lanes["c_r"].successors == ["out_r"] and lanes["c_l"].successors == ["out_l"]  # inferred
    assert lanes["in_r"].left == "in_l" and lanes["in_l"].right == "in_r" and lanes["in_r"].right is None
    assert lanes["c_r"].left is None  # connectors typed as such get no neighbours
    assert notes.counts["successor links inferred from geometry"] == 2
    assert notes.counts["neighbour links inferred from geometry"] == 4
    # one ROADBLOCK holds both lanes of a road (they are neighbours)
    assert polygons_at(m, (-50, -1.75), {"ROADBLOCK"}) == polygons_at(m, (-50, 1.75), {"ROADBLOCK"})


def test_unmarked_junction_lanes_are_connectors_by_the_crossing_rule():
    """Waymo types every lane LANE_SURFACE_STREET: a north-south road crossing the junction marks it."""
    features = fx.road()
    for fid in ("c_r", "c_l"):
        features[fid]["type"] = "LANE_SURFACE_STREET"
    features["s_in"] = fx.lane(-40, -10, 0.0, polygon=False, exit=["s_c"])
    features["s_c"] = fx.lane(-10, 10, 0.0, polygon=False, entry=["s_in"], exit=["s_out"])
    features["s_out"] = fx.lane(10, 40, 0.0, polygon=False, entry=["s_c"])
    for fid in ("s_in", "s_c", "s_out"):  # the same lanes turned to run north at x = 10
        xy = features[fid]["polyline"]
        features[fid]["polyline"] = np.column_stack([np.full(len(xy), 10.0), xy[:, 0], xy[:, 2]])
    m, _ = scenario_map("f.pkl", features, "waymo", ScenarioNetConfig())
    kinds = {p.id: p.type for p in m.polygons}
    assert {i for i, k in kinds.items() if k == "LANE_CONNECTOR"} == {"c_r", "c_l", "s_c"}
    assert kinds["s_in"] == kinds["in_r"] == "LANE"
    junction = polygons_at(m, (10, 0), {"INTERSECTION"})
    assert junction and junction == polygons_at(m, (2, -1.75), {"INTERSECTION"})  # one junction


def test_recorded_neighbours_are_kept_and_only_missing_ones_inferred():
    features = fx.road()
    features["in_r"]["left_neighbor"] = [{"feature_id": "in_l", "self_start_index": "0", "boundaries": []}]  # Waymo
    features["out_l"]["right_neighbor"] = ["out_r"]
    m, notes = scenario_map("f.pkl", features, "waymo", ScenarioNetConfig())
    lanes = {ln.id: ln for ln in m.lanes}
    assert (lanes["in_r"].left, lanes["in_l"].right, lanes["out_l"].right, lanes["out_r"].left) == (
        "in_l", "in_r", "out_r", "out_l")
    assert notes.counts["neighbour links inferred from geometry"] == 2


def test_speed_limits_default_where_missing_or_placeholder():
    features = fx.road()
    features["in_r"]["speed_limit_mph"] = 25
    features["in_l"]["speed_limit_mph"] = 0  # Waymo's "unknown"
    sn = ScenarioNetConfig(default_speed_limit_mps=12.0)
    lanes = {ln.id: ln for ln in scenario_map("f.pkl", features, "waymo", sn)[0].lanes}
    assert lanes["in_r"].speed_limit == pytest.approx(25 * 0.44704)
    assert lanes["in_l"].speed_limit == 12.0 and lanes["out_r"].speed_limit == 12.0
    assert lanes["c_r"].speed_limit == pytest.approx(100 / 3.6)  # a waymo limit is the lane's own
    lanes = {ln.id: ln for ln in scenario_map("f.pkl", features, "nuscenes", sn)[0].lanes}
    assert lanes["c_r"].speed_limit == 12.0 and lanes["in_r"].speed_limit == 12.0  # nuScenes' are placeholders


def test_waymo_style_lanes_without_polygons_get_their_recorded_width():
    m, notes = scenario_map("f.pkl", fx.waymo_road(3.0), "waymo", ScenarioNetConfig())
    area = {p.id: shapely.Polygon(p.exterior).area for p in m.polygons}
    assert area["in_r"] == pytest.approx(150 * 3.0, rel=1e-3)
    assert area["c_r"] == pytest.approx(20 * 3.0, rel=1e-3)  # from the lanes it connects
    assert notes.counts["lane polygons built from centrelines"] == 6


def _lit(statuses_c_r, **extra_lights) -> dict:
    sd = fx.scenario("lit", dataset="waymo")
    sd["dynamic_map_states"] = {"l_r": fx.light("c_r", statuses_c_r), **extra_lights}
    return sd


RED_THEN_GREEN = ["LANE_STATE_STOP"] * 50 + ["LANE_STATE_GO"] * (fx.FRAMES - 50)  # red until t = 5 s


def test_red_lights_are_the_lanes_red_at_t0(tmp_path):
    lights = {"l_l": fx.light("c_l", ["TRAFFIC_LIGHT_GREEN"] * fx.FRAMES),
              "l_x": fx.light("nowhere", ["TRAFFIC_LIGHT_RED"] * fx.FRAMES),
              "l_a": fx.light("c_l", [1] + [None] * (fx.FRAMES - 1))}  # Waymo's enum: 1 = ARROW_STOP, at t = 0 only
    samples, _ = run(one_db(tmp_path, _lit(RED_THEN_GREEN, **lights)))
    assert [s.map.red_lights for s in samples] == [["c_r"] if s.meta["t0"] < 5.0 else [] for s in samples]
    assert "1 traffic lights of lanes not in the map dropped" in samples[0].meta["fixes"]


def test_pdm_closed_stops_at_the_red_light_of_a_scenario(tmp_path):
    # t0 = 3 s: the ego centre is at x = -30, the junction (c_r's near edge) at x = 0; at 10 m/s and a
    # 13.4 m/s default limit PDM-Closed crosses it within 4 s when the light is green, and stays short when red
    from pipeline.pdms import Scorer

    def front_and_edge(statuses):
        (s,) = [s for s in run(one_db(tmp_path / str(len(statuses)), _lit(statuses)))[0] if s.meta["t0"] == 3.0]
        edge = min(p.exterior[:, 0].min() for p in s.map.polygons if p.id == "c_r")
        front = Scorer().prepare(s).reference_poses[-1, 0] + s.ego_params.rear_axle_to_center + s.ego_params.length / 2
        return front, edge, s.map.red_lights

    front, edge, red = front_and_edge(RED_THEN_GREEN)
    assert red == ["c_r"] and front < edge
    front, edge, red = front_and_edge(["TRAFFIC_LIGHT_GREEN"] * (fx.FRAMES - 1) + ["LANE_STATE_GO"])
    assert red == [] and front > edge + 5.0


@pytest.mark.parametrize("statuses, field", [
    (["LANE_STATE_STOP"] * 10, "dynamic_map_states[l_r].state.object_state"),
    (["LANE_STATE_GO"] * 3 + ["PURPLE"] * (fx.FRAMES - 3), "dynamic_map_states[l_r].state.object_state[3]"),
])
def test_bad_light_states_name_file_and_field(tmp_path, statuses, field):
    with pytest.raises(DataError, match=re.escape(f"sd_waymo_test_lit.pkl: field '{field}'")):
        run(one_db(tmp_path, _lit(statuses)))


# ------------------------------------------------------------------------------------------------ splits, layout

def test_split_by_log_and_location(tmp_path):
    scenarios = [fx.scenario(f"s{i}", meta={"log_name": f"log{i % 3}"}) for i in range(12)]
    units = scenarionet.work_units(config(one_db(tmp_path, *scenarios), "data.scenarionet.test_fraction=0.5"))
    by_log = {}
    for u in units:
        by_log.setdefault(u.log, set()).add(u.split)
    assert set(by_log) == {"log_name:log0", "log_name:log1", "log_name:log2"}
    assert all(len(splits) == 1 for splits in by_log.values())
    held_out = scenarionet.work_units(config(tmp_path / "db", "data.scenarionet.test_fraction=0",
                                             "data.scenarionet.test_locations=[boston-seaport]"))
    assert {u.split for u in held_out} == {"test"}
    train = scenarionet.work_units(config(tmp_path / "db", "data.scenarionet.test_fraction=0"))
    assert {u.split for u in train} == {"train"}


def test_a_folder_of_databases_and_a_combined_mapping(tmp_path):
    fx.write_database(tmp_path / "all" / "a", [fx.scenario("a0")])
    fx.write_database(tmp_path / "all" / "b", [fx.scenario("b0"), fx.scenario("b1")], subfolder="part_0")
    units = scenarionet.work_units(config(tmp_path / "all"))
    assert [u.scenario for u in units] == ["sd_nuscenes_test_a0.pkl", "sd_nuscenes_test_b0.pkl",
                                           "sd_nuscenes_test_b1.pkl"]
    assert units[1].file == str(tmp_path / "all" / "b" / "part_0" / "sd_nuscenes_test_b0.pkl")
    samples, _ = run(tmp_path / "all")
    assert {s.meta["log"] for s in samples} == {"a0", "b0", "b1"}


def test_prepare_writes_shards_that_read_back(tmp_path):
    db = one_db(tmp_path, fx.scenario("s0"), fx.scenario("s1", meta={"map": "singapore-onenorth"}))
    prepare(config(db, f"data.out={tmp_path / 'out'}", "data.processes=1", "data.scenarionet.test_fraction=0",
                   "data.scenarionet.test_locations=[singapore-onenorth]"))
    train, test = (list(shards.read_samples(tmp_path / "out", split)) for split in ("train", "test"))
    assert len(train) == len(test) == 10
    assert {s.meta["log"] for s in test} == {"s1"} and test[0].meta["fixes"] == train[0].meta["fixes"]


def test_the_manifest_counts_each_dataset_of_a_database_apart(tmp_path):
    db = one_db(tmp_path, fx.scenario("s0"), fx.scenario("s1", dataset="waymo"), fx.scenario("s2"))
    manifest = prepare(config(db, f"data.out={tmp_path / 'out'}", "data.processes=1", "data.split=test"))
    assert manifest["sources"] == {"scenarionet/nuscenes": {"train": 0, "test": 20},
                                   "scenarionet/waymo": {"train": 0, "test": 10}}


# ------------------------------------------------------------------------------------------------ bad input

def _bad(sd, path, value):
    *keys, last = path
    node = sd
    for k in keys:
        node = node[k]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return sd


NAN_POS = np.full((fx.FRAMES, 3), np.nan)


@pytest.mark.parametrize("path, value, field", [
    (("metadata", "sdc_id"), "nobody", "metadata.sdc_id"),
    (("metadata", "ts"), np.arange(fx.FRAMES) * 0.5, "metadata.ts"),
    (("tracks", "car", "state", "position"), NAN_POS, "tracks[car].state.position"),
    (("tracks", "car", "state", "width"), np.zeros((fx.FRAMES, 1)), "tracks[car].state.width"),
    (("tracks", "car", "state", "heading"), KeyError, "tracks[car].state.heading"),
    (("tracks", "car", "type"), "SPACESHIP", "tracks[car].type"),
    (("map_features", "in_r", "polyline"), np.array([[0.0, np.inf]]), "map_features[in_r].polyline"),
    (("map_features",), [], "map_features"),
])
def test_bad_input_names_file_and_field(tmp_path, path, value, field):
    db = one_db(tmp_path, _bad(fx.scenario("s0"), path, value))
    with pytest.raises(DataError, match=re.escape(f"sd_nuscenes_test_s0.pkl: field '{field}'")):
        run(db)
    samples, report = run(db, on_error="skip")
    assert samples == [] and sum(report.counts.values()) == 1 and "sd_nuscenes_test_s0.pkl" in \
        report.entries[0]["message"]


def test_truncated_and_code_naming_pickles_are_refused(tmp_path):
    db = one_db(tmp_path)
    f = fx.file_of(db, fx.scenario("s0"))
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(DataError, match=r"sd_nuscenes_test_s0.pkl: field 'pickle'"):
        run(db)
    f.write_bytes(pickle.dumps({"tracks": shapely.Point(0, 0)}))  # any class but plain data is refused
    with pytest.raises(DataError, match="refusing to load"):
        run(db)
    (db / "dataset_summary.pkl").write_bytes(b"junk")
    with pytest.raises(DataError, match=r"dataset_summary.pkl: field 'pickle'"):
        scenarionet.work_units(config(db))
    with pytest.raises(DataError, match="data.root"):
        scenarionet.work_units(config(tmp_path / "nothing"))


def test_a_short_sdc_track_is_counted(tmp_path):
    sd = fx.scenario("s0")
    sd["tracks"]["ego"]["state"]["valid"][50:] = False
    samples, report = run(one_db(tmp_path, sd))
    assert samples == []
    assert report.counts == {"ego_track_too_short": 1}
