"""The navsim source on a workspace written in NAVSIM's real layout (tests/navsim_fixture.py).

Expected values are worked out by hand from the fixture's road-frame description (ego on lane 1012 at
s = -50 + 5 k, d = -1.75, heading THETA; see the fixture's docstring), not by re-running the code under test.
"""

from __future__ import annotations

import os
import pickle
import shutil
import struct

import numpy as np
import pytest
import shapely

from data_prep import navsim, shards
from data_prep.navsim_logs import CAMERAS, load_log, parse_frame, quaternion_yaw
from data_prep.navsim_scene import ego_footprint, ego_history
from data_prep.nuplan_gpkg import gpkg_wkb
from data_prep.nuplan_map import load_map
from data_prep.nuplan_route import intersection_turn, plan_route
from data_prep.nuplan_utm import lonlat_to_utm, utm_to_lonlat
from data_prep.skips import SkipReport
from pipeline.config import load_config
from pipeline.errors import DataError
from pipeline.scene import AGENT_TYPES, EgoParams
from tests import navsim_fixture as fx

W, H = 32, 16


@pytest.fixture
def ws(tmp_path):
    load_map.cache_clear()
    return fx.write_workspace(tmp_path / "dataset")


def config(ws, *overrides):
    return load_config(["data.source=navsim", f"data.root={ws.root}", f"data.navsim_split={fx.SPLIT}",
                        f"data.render.width={W}", f"data.render.height={H}", *overrides], path=None)


def run(ws, *overrides, on_error="raise"):
    cfg = config(ws, *overrides)
    report = SkipReport(on_error)
    samples = [s for unit in navsim.work_units(cfg) for s in navsim.unit_samples(unit, cfg, report)]
    return samples, report


def local(s, d, k_ego):
    """Road-frame point -> the rear-axle frame of the ego at frame k_ego (the road runs along the ego's x)."""
    return np.array([s - fx.ego_s(k_ego), d - fx.EGO_D])


# ------------------------------------------------------------------------------------------- building blocks

@pytest.mark.parametrize("zone, lon, lat, easting, northing", [  # from pyproj 3.7.2, EPSG:4326 -> EPSG:326zz
    (11, -115.1728, 36.1147, 664450.9751, 3998216.3353),
    (11, -119.9, 35.1, 235654.0084, 3887981.4292),
    (19, -71.0589, 42.3601, 330448.1065, 4691812.0595),
    (17, -79.95, 40.41, 589090.1439, 4473794.0455),
    (48, 103.79, 1.30, 365381.6548, 143721.5605),
    (33, 15.0, 45.0, 500000.0, 4982950.4002),
])
def test_utm_projection_matches_reference_and_inverts(zone, lon, lat, easting, northing):
    e, n = lonlat_to_utm(lon, lat, zone)
    assert abs(e - easting) < 1e-3 and abs(n - northing) < 1e-3
    lo, la = utm_to_lonlat(e, n, zone)
    assert abs(lo - lon) < 1e-8 and abs(la - lat) < 1e-8  # ~1 mm


def test_quaternion_yaw_follows_pyquaternion():
    assert quaternion_yaw([np.cos(0.35), 0, 0, np.sin(0.35)]) == pytest.approx(0.7)
    assert quaternion_yaw(2.0 * np.array([np.cos(1.5), 0, 0, np.sin(1.5)])) == pytest.approx(3.0)  # not unit
    # pyquaternion: R = R_x(roll) R_y(pitch) R_z(yaw); the yaw survives pitch and roll in that composition
    assert quaternion_yaw(fx._quaternion(-2.5, 0.08, -0.05)) == pytest.approx(-2.5)


def test_gpkg_header_is_stripped_for_every_envelope_and_byte_order():
    wkb = shapely.to_wkb(shapely.Point(1.5, -2.0))
    for flags, envelope in [(0x01, 0), (0x00, 0), (0x03, 32), (0x05, 48), (0x09, 64)]:
        blob = b"GP\x00" + bytes([flags]) + struct.pack("<i", 4326) + b"\x00" * envelope + wkb
        assert shapely.from_wkb(gpkg_wkb(blob)).equals(shapely.Point(1.5, -2.0))
    assert gpkg_wkb(b"GP\x00\x11" + struct.pack("<i", 4326)) is None  # empty-geometry flag
    # no magic; the extended-type flag; an envelope indicator of 7
    for bad in (wkb, b"GP\x00\x21" + b"\x00" * 4 + wkb, b"GP\x00\x0f" + b"\x00" * 4 + wkb):
        with pytest.raises(ValueError):
            gpkg_wkb(bad)


def test_map_topology_and_projection(ws):
    m = load_map(ws.map)
    assert m.blocks["100"].interior == ["1011", "1012"] and not m.blocks["100"].connector
    assert m.blocks["200"].interior == ["2001", "2002"] and m.blocks["200"].connector
    assert sorted(m.lanes["1012"].successors) == ["2002", "2003"]
    assert m.lanes["2002"].successors == ["1022"] and m.lanes["2003"].successors == ["1031"]
    assert (m.lanes["1011"].left, m.lanes["1011"].right, m.lanes["1012"].left) == (None, "1012", "1011")
    assert m.lanes["1012"].speed_limit == pytest.approx(fx.LANE_SPEED) and m.lanes["2003"].speed_limit is None
    expected = fx.to_utm(np.arange(-60, 41, 10.0), -1.75)  # WGS84 in the file, back in UTM after loading
    assert np.abs(m.lanes["1012"].baseline - expected).max() < 2e-3
    assert m.lanes["1012"].length == pytest.approx(100.0, abs=1e-2)


def test_drivable_map_holds_pdm_layers_within_100m(ws):
    m = load_map(ws.map)
    center = fx.to_utm(fx.ego_s(3) + EgoParams().rear_axle_to_center, fx.EGO_D)
    found = {}
    for obj_id, kind, _ in m.drivable_polygons(center, 100.0):
        found.setdefault(kind, set()).add(obj_id)
    assert found == {
        "ROADBLOCK": {"100", "101", "102"},
        "LANE": {"1011", "1012", "1021", "1022", "1031"},
        "LANE_CONNECTOR": {"2001", "2002", "2003"},  # the roadblock connectors' own polygons are not added
        "INTERSECTION": {"400"},
        "CARPARK_AREA": {"500"},
    }  # roadblock 103 and its lane, 500 m ahead, are outside


def _ego_at(s_road: float) -> tuple[np.ndarray, shapely.Geometry]:
    ego = EgoParams()
    pose = np.array([*fx.to_utm(s_road, fx.EGO_D), fx.THETA])
    return pose, ego_footprint(pose, ego)


def test_route_dijkstra_stays_on_route_and_finds_the_turn(ws):
    m = load_map(ws.map)
    pose, footprint = _ego_at(10.0)  # lane 1012, 30 m before the connectors
    ahead = plan_route(m, ["100", "200", "101"], pose, footprint)
    assert ahead.path == ["1012", "2002", "1022"] and intersection_turn(m, ahead, pose) == "straight"
    right = plan_route(m, ["100", "201", "102"], pose, footprint)
    assert right.path == ["1012", "2003", "1031"] and intersection_turn(m, right, pose) == "right"
    np.testing.assert_allclose(right.centerline[-1], fx.to_utm(63.5, -100.0), atol=2e-3)
    far, _ = _ego_at(-40.0)  # 80 m before the intersection: nothing to say about it yet
    assert intersection_turn(m, plan_route(m, ["100", "201", "102"], far, _ego_at(-40.0)[1]), far) is None
    # a route the map cannot complete: the deepest reachable lanes, not an error
    assert plan_route(m, ["100", "103"], pose, footprint).path == ["1012"]


def test_ego_history_velocities_are_rotated_into_the_current_frame(ws):
    frames = [parse_frame(ws.log, k, raw) for k, raw in enumerate(load_log(ws.log)[:4])]
    frames[0].pose = frames[3].pose + [0.0, 0.0, np.pi / 2]  # oldest frame faced +90 deg, driving at 10 m/s
    frames[0].dynamics = np.array([10.0, 0.0, 1.0, 0.0])
    hist = ego_history(frames)
    np.testing.assert_allclose(hist[0, 3:7], [0.0, 10.0, 0.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(hist[3], [0, 0, 0, 10.0, 0, 0, 0], atol=1e-5)


# ------------------------------------------------------------------------------------------- whole samples

def test_scenes_follow_navsim_scene_filter(ws):
    samples, report = run(ws)
    # 20 frames -> windows starting at 0..6; window 2's current frame (5) has no route
    assert [s.meta["token"] for s in samples] == [fx.frame_token(k) for k in (3, 4, 6, 7, 8, 9)]
    assert report.counts == {"navsim: no route at the current frame": 1}
    assert [s.meta["t0"] for s in samples] == [1.5, 2.0, 3.0, 3.5, 4.0, 4.5]


def test_ego_history_expert_command_and_meta(ws):
    samples, _ = run(ws)
    s = samples[0]
    np.testing.assert_allclose(s.ego_history[:, :3], [[-15, 0, 0], [-10, 0, 0], [-5, 0, 0], [0, 0, 0]], atol=1e-3)
    np.testing.assert_allclose(s.ego_history[:, 3:], [[10, 0, 0, 0]] * 4, atol=1e-5)
    np.testing.assert_allclose(s.expert, [[5.0 * i, 0, 0] for i in range(1, 9)], atol=1e-3)
    assert [x.command for x in samples] == [1, 0, 1, 1, 1, 1]  # frame 4's one-hot says left
    assert samples[0].instruction == "keep lane and go straight"  # no intersection within 40 m of the route
    assert samples[1].instruction == "follow the road to the left"
    assert s.meta["source"] == "navsim" and s.meta["log"] == fx.LOG_NAME and s.meta["location"] == fx.LOCATION
    assert s.meta["ego"] == EgoParams().__dict__ and s.meta["navsim_split"] == fx.SPLIT
    assert s.meta["split"] in ("train", "test")


def test_agents_are_interpolated_to_10hz_in_the_current_frame(ws):
    s = run(ws)[0][0]  # current frame 3: ego at s = -35
    a = s.agents
    assert a.tokens == ["veh1", "ped1", "cone1"]  # in order of first appearance from the current frame on
    assert [AGENT_TYPES[t] for t in a.types] == ["VEHICLE", "PEDESTRIAN", "TRAFFIC_CONE"]
    np.testing.assert_allclose(a.size, [[4.5, 1.9, 1.6], [0.6, 0.6, 1.8], [0.4, 0.4, 0.7]])
    veh, ped, cone = (a.states[i] for i in range(3))
    assert a.valid[0].all()  # seen in every frame 3..13
    np.testing.assert_allclose(veh[0, :2], local(-34.0, 1.75, 3), atol=1e-3)
    np.testing.assert_allclose(veh[5, :2], local(-32.0, 1.75, 3), atol=1e-3)  # t = 0.5 s
    np.testing.assert_allclose(veh[3, :2], local(-32.8, 1.75, 3), atol=1e-3)  # t = 0.3 s, between frames
    np.testing.assert_allclose(veh[:, 2:], np.tile([0.0, 4.0, 0.0], (51, 1)), atol=1e-4)
    # the cone is seen in frame 10 only: frozen in all 51 frames; a static class has no velocity (its NaN ignored)
    assert a.valid[2].all()
    np.testing.assert_allclose(cone[:, :2], np.tile(local(10.0, -4.0, 3), (51, 1)), atol=1e-3)
    np.testing.assert_allclose(cone[:, 2], -fx.THETA, atol=1e-5)
    np.testing.assert_allclose(cone[:, 3:], 0.0)
    # the pedestrian is seen in frames 8..12 = t 2.5 .. 4.5 s
    np.testing.assert_array_equal(np.flatnonzero(a.valid[1]), np.arange(25, 46))
    np.testing.assert_allclose(ped[25, :2], local(-14.0, 6.0, 3), atol=1e-3)
    np.testing.assert_allclose(ped[45, :2], local(-11.0, 6.0, 3), atol=1e-3)
    np.testing.assert_allclose(ped[30, 3:], [1.5, 0.0], atol=1e-4)


def test_map_route_and_drivable_area_in_the_ego_frame(ws):
    s = run(ws)[0][0]
    m = s.map
    assert sorted(m.route_lane_ids) == ["1011", "1012", "1021", "1022", "2001", "2002"]
    # PDM-Closed's path from the ego's lane: 1012 -> 2002 -> 1022, i.e. d = -1.75 from s = -60 to 200
    np.testing.assert_allclose(m.route[:, 1], 0.0, atol=2e-3)
    assert m.route[0, 0] == pytest.approx(-60 - fx.ego_s(3), abs=2e-3)
    assert m.route[-1, 0] == pytest.approx(200 - fx.ego_s(3), abs=2e-3)
    roadblock = next(p for p in m.polygons if p.type == "ROADBLOCK" and p.id == "100")
    xy = roadblock.exterior.astype(np.float64)
    assert xy[:, 0].min() == pytest.approx(-60 - fx.ego_s(3), abs=2e-3)
    assert xy[:, 1].min() == pytest.approx(-3.5 - fx.EGO_D, abs=2e-3)
    lanes = {lane.id: lane for lane in m.lanes}
    assert sorted(lanes) == ["1011", "1012", "1021", "1022", "1031", "2001", "2002", "2003"]
    assert sorted(lanes["1012"].successors) == ["2002", "2003"] and lanes["1012"].left == "1011"
    drivable = shapely.union_all([shapely.Polygon(p.exterior) for p in m.polygons_of({"ROADBLOCK"})])
    assert shapely.contains_xy(drivable, s.expert[:, 0], s.expert[:, 1]).all()


def test_red_lights_of_the_current_frame_stop_pdm_closed(ws):
    from pipeline.pdms import Scorer

    green = run(ws)[0][-1]  # current frame 9, 45 m before connector 2002 of the ego's route 1012 -> 2002 -> 1022
    _mutate(ws, lambda frames: [f.__setitem__("traffic_lights", [(2002, k == 9), (2001, False), (999, True)])
                                for k, f in enumerate(frames)])
    samples = run(ws)[0]
    assert [s.map.red_lights for s in samples] == [["2002"] if s is samples[-1] else [] for s in samples]
    front = EgoParams().rear_axle_to_center + EgoParams().length / 2
    edge = min(p.exterior[:, 0].min() for p in samples[-1].map.polygons if p.id == "2002")
    red_end, green_end = (Scorer().prepare(s).reference_poses[-1, 0] + front for s in (samples[-1], green))
    assert red_end < edge < green_end


def test_cameras_are_the_logs_jpegs_in_order(ws):
    s = run(ws)[0][0]  # cameras of frames 2 (t0 - 0.5 s) and 3 (t0)
    assert s.cameras.shape == (2, 3, H, W, 3) and s.cameras.dtype == np.uint8
    for f, k in enumerate((2, 3)):
        for c, cam in enumerate(CAMERAS):
            assert np.abs(s.cameras[f, c].astype(int) - fx.camera_colour(cam, k)).max() <= 6, (f, cam)
    assert run(ws, "data.render.enabled=false")[0][0].cameras is None


def test_samples_survive_the_shard_encoding(ws):
    for s in run(ws)[0][:2]:
        back = shards.decode_sample({"__key__": "k", **shards.encode_sample(s).members})
        np.testing.assert_array_equal(back.agents.states, s.agents.states)
        np.testing.assert_array_equal(back.map.route, s.map.route)
        assert back.meta == s.meta and back.instruction == s.instruction


def test_split_is_by_log_hash_or_by_folder(ws):
    assert {u.split for u in navsim.work_units(config(ws, "data.navsim_test_fraction=1.0"))} == {"test"}
    assert {u.split for u in navsim.work_units(config(ws, "data.navsim_test_fraction=0.0"))} == {"train"}
    shutil.copytree(ws.root / "navsim_logs" / fx.SPLIT, ws.root / "navsim_logs" / "test")
    units = navsim.work_units(config(ws, f"data.navsim_split={fx.SPLIT},test"))
    assert [(u.split_folder, u.split) for u in units] == [(fx.SPLIT, "train"), ("test", "test")]
    samples, _ = run(ws, "data.navsim_test_fraction=1.0")
    assert {s.meta["split"] for s in samples} == {"test"}
    with pytest.raises(DataError, match="navsim_logs/nope"):
        navsim.work_units(config(ws, "data.navsim_split=nope"))


# ------------------------------------------------------------------------------------------- bad input

def _mutate(ws, fn):
    frames = ws.frames()
    fn(frames)
    ws.write_frames(frames)


def test_truncated_pickle_names_the_file(ws):
    data = ws.log.read_bytes()
    ws.log.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=rf"{ws.log.name}: field 'pickle'"):
        run(ws)
    samples, report = run(ws, on_error="skip")
    assert samples == [] and report.counts == {"navsim: unreadable log pickle": 1}


def test_pickle_naming_other_code_is_refused(ws):
    class Sneaky:
        def __reduce__(self):
            return os.getcwd, ()

    ws.log.write_bytes(pickle.dumps([{"token": Sneaky()}]))
    with pytest.raises(DataError, match=r"refusing to load posix\.getcwd|refusing to load os\.getcwd"):
        run(ws)


@pytest.mark.parametrize("mutate, field, reason", [
    (lambda f: f[19].pop("ego_dynamic_state"), r"frames\[19\]\.ego_dynamic_state", "navsim: missing key"),
    (lambda f: f[19]["ego2global_translation"].__setitem__(0, np.inf), r"frames\[19\]\.ego2global_translation",
     "navsim: non-finite value"),
    (lambda f: f[19]["anns"]["gt_velocity_3d"].__setitem__((0, 0), np.nan), r"frames\[19\]\.anns\.gt_velocity_3d\[0\]",
     "navsim: non-finite value"),
    (lambda f: f[19]["anns"].pop("track_tokens"), r"frames\[19\]\.anns\.track_tokens", "navsim: missing key"),
    (lambda f: f[19]["anns"]["gt_boxes"].__setitem__((0, 1), np.nan), r"frames\[19\]\.anns\.gt_boxes\[0\]",
     "navsim: non-finite value"),
    (lambda f: f[19]["anns"]["gt_boxes"].__setitem__((0, 4), 0.0), r"frames\[19\]\.anns\.gt_boxes\[0\]",
     "navsim: zero-size box"),
    (lambda f: f[19]["anns"]["gt_names"].__setitem__(0, "ufo"), r"frames\[19\]\.anns\.gt_names",
     "navsim: unknown class"),
    (lambda f: f[19]["cams"].pop("CAM_R0"), r"frames\[19\]\.cams\.CAM_R0", "navsim: missing key"),
    (lambda f: f[19].__setitem__("traffic_lights", [(2001, "red")]), r"frames\[19\]\.traffic_lights",
     "navsim: malformed value"),
])
def test_malformed_frame_names_file_and_field(ws, mutate, field, reason):
    _mutate(ws, mutate)
    with pytest.raises(DataError, match=rf"{ws.log.name}: field '{field}"):
        run(ws)
    samples, report = run(ws, on_error="skip")
    # frame 19 is only in the last window (current frame 9): it is dropped, the other five are kept
    assert [s.meta["token"] for s in samples] == [fx.frame_token(k) for k in (3, 4, 6, 7, 8)]
    assert report.counts == {reason: 1, "navsim: window contains a malformed frame": 1,
                             "navsim: no route at the current frame": 1}


def test_missing_jpeg_names_the_image_and_the_field(ws):
    image = ws.image(3, "CAM_R0")
    image.unlink()
    with pytest.raises(DataError, match=rf"{image.name}: field 'frames\[3\]\.cams\.CAM_R0\.data_path'"):
        run(ws)
    samples, report = run(ws, on_error="skip")  # frame 3's images are used by the scenes at frames 3 and 4
    assert [s.meta["token"] for s in samples] == [fx.frame_token(k) for k in (6, 7, 8, 9)]
    assert report.counts["navsim: missing camera image"] == 2


def test_corrupt_jpeg_is_reported(ws):
    ws.image(3, "CAM_F0").write_bytes(b"\xff\xd8 not a jpeg")
    with pytest.raises(DataError, match=r"frames\[3\]\.cams\.CAM_F0\.data_path"):
        run(ws)


def test_missing_or_corrupt_map_names_the_map_file(ws):
    ws.map.write_bytes(b"SQLite format 3\x00" + b"\x00" * 100)
    with pytest.raises(DataError, match=r"map\.gpkg"):
        run(ws)
    load_map.cache_clear()
    ws.map.unlink()
    samples, report = run(ws, on_error="skip")
    assert samples == [] and report.counts == {"navsim: map file missing": 1,
                                               "navsim: no route at the current frame": 1}


def test_route_missing_from_the_map_is_reported(ws):
    _mutate(ws, lambda f: f[3].__setitem__("roadblock_ids", ["100", "999999"]))
    with pytest.raises(DataError, match=r"frames\[3\]\.roadblock_ids.*999999"):
        run(ws)
