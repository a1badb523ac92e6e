"""The commonroad source: XML parsing (2018b, 2020a), the lanelet map, smoothing, windows and splits,
bad input, and the real NGSIM files (a few of them, through the ngsim_dir fixture)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import shapely

from data_prep import commonroad as cr
from data_prep.commonroad_xml import read_scenario, traffic_signature
from data_prep.lanelets import lanelet_map
from data_prep.skips import SkipReport
from pipeline.config import load_config
from pipeline.errors import DataError
from pipeline.scene import DRIVABLE_POLYGON_TYPES


# --- small XML files ---------------------------------------------------------------------------------
def rect_lanelet(lid, x0, x1, y_right, y_left, succ=(), pred=(), adj_left=None, adj_right=None, left_same=True,
                 speed=None, signs=(), eastbound=True) -> str:
    """An axis-aligned lanelet from x0 to x1 (eastbound) or x1 to x0 (westbound) between two y values."""
    xs = (x0, x1) if eastbound else (x1, x0)
    left_y, right_y = (y_left, y_right) if eastbound else (y_right, y_left)
    return lanelet(lid, [(x, left_y) for x in xs], [(x, right_y) for x in xs], succ, pred, adj_left, adj_right,
                   left_same, speed, signs)


def lanelet(lid, left, right, succ=(), pred=(), adj_left=None, adj_right=None, left_same=True, speed=None,
            signs=()) -> str:
    pts = lambda ps: "".join(f"<point><x>{x}</x><y>{y}</y></point>" for x, y in ps)  # noqa: E731
    body = f"<leftBound>{pts(left)}</leftBound><rightBound>{pts(right)}</rightBound>"
    body += "".join(f'<predecessor ref="{p}"/>' for p in pred) + "".join(f'<successor ref="{s}"/>' for s in succ)
    if adj_left:
        body += f'<adjacentLeft ref="{adj_left}" drivingDir="{"same" if left_same else "opposite"}"/>'
    if adj_right:
        body += f'<adjacentRight ref="{adj_right}" drivingDir="same"/>'
    if speed is not None:
        body += f"<speedLimit>{speed}</speedLimit>"
    body += "".join(f'<trafficSign ref="{s}"/>' for s in signs)
    return f'<lanelet id="{lid}">{body}</lanelet>'


def state(tag, t, x, y, h, v=0.0) -> str:
    return (f"<{tag}><position><point><x>{x}</x><y>{y}</y></point></position><orientation><exact>{h}</exact>"
            f"</orientation><time><exact>{t}</exact></time><velocity><exact>{v}</exact></velocity>"
            f"<acceleration><exact>0.0</exact></acceleration></{tag}>")


def obstacle(oid, xy, h=0.0, length=4.5, width=1.8, version="2018b", otype="car") -> str:
    states = [state("initialState" if t == 0 else "state", t, x, y, h) for t, (x, y) in enumerate(xy)]
    shape = f"<shape><rectangle><length>{length}</length><width>{width}</width></rectangle></shape>"
    traj = f"<trajectory>{''.join(states[1:])}</trajectory>" if len(states) > 1 else ""
    if version == "2018b":
        return f'<obstacle id="{oid}"><role>dynamic</role><type>{otype}</type>{shape}{states[0]}{traj}</obstacle>'
    return f'<dynamicObstacle id="{oid}"><type>{otype}</type>{shape}{states[0]}{traj}</dynamicObstacle>'


def planning_problem(pid="900", x=0.0) -> str:
    return (f'<planningProblem id="{pid}"><initialState><position><point><x>{x}</x><y>0</y></point></position>'
            f"<orientation><exact>0</exact></orientation><time><exact>0</exact></time></initialState>"
            f"</planningProblem>")


def scenario(body: str, version="2018b", benchmark="USA_Test-1_1_T-1") -> str:
    return (f'<?xml version="1.0" encoding="utf-8"?>\n<commonRoad commonRoadVersion="{version}" '
            f'benchmarkID="{benchmark}" timeStepSize="0.1">{body}</commonRoad>\n')


def straight_road(obstacles: str = "", extra: str = "") -> str:
    """Lanelets 1 (right) and 2 (left) eastbound over x in [0, 100], followed by 3 and 4 over [100, 200];
    5 westbound beside 2 (opposite direction). A speed limit on 1."""
    lanes = (rect_lanelet("1", 0, 100, 0, 3.5, succ=["3"], adj_left="2", speed=13.4112)
             + rect_lanelet("2", 0, 100, 3.5, 7, succ=["4"], adj_right="1", adj_left="5", left_same=False)
             + rect_lanelet("3", 100, 200, 0, 3.5, pred=["1"], adj_left="4")
             + rect_lanelet("4", 100, 200, 3.5, 7, pred=["2"], adj_right="3")
             + rect_lanelet("5", 0, 100, 7, 10.5, eastbound=False))
    return lanes + obstacles + extra


def ego_xy(n=70, x0=5.0, speed=10.0) -> list[tuple[float, float]]:
    return [(x0 + speed * 0.1 * k, 1.75) for k in range(n)]


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def cfg_for(root: Path, *extra: str):
    return load_config([f"data.root={root}", "data.source=commonroad", "data.render.enabled=false", *extra])


# --- parsing and the map -----------------------------------------------------------------------------
def test_parse_2018b(tmp_path):
    f = write(tmp_path / "USA_Test-1_1_T-1.xml", scenario(straight_road(obstacle("10", ego_xy(3)))))
    scn = read_scenario(f)
    assert (scn.version, scn.dt, scn.benchmark_id) == ("2018b", 0.1, "USA_Test-1_1_T-1")
    ll = {x.id: x for x in scn.lanelets}
    np.testing.assert_allclose(ll["1"].left, [[0, 3.5], [100, 3.5]])
    np.testing.assert_allclose(ll["1"].right, [[0, 0], [100, 0]])
    assert ll["1"].successors == ["3"] and ll["3"].predecessors == ["1"]
    assert ((ll["2"].adj_left, ll["2"].adj_left_same, ll["2"].adj_right, ll["2"].adj_right_same)
            == ("5", False, "1", True))
    assert ll["1"].speed_limit == pytest.approx(13.4112) and ll["2"].speed_limit is None
    (o,) = scn.obstacles
    assert (o.id, o.type, o.length, o.width, o.static) == ("10", "car", 4.5, 1.8, False)
    assert o.steps.tolist() == [0, 1, 2]
    np.testing.assert_allclose(o.xy, [[5, 1.75], [6, 1.75], [7, 1.75]])


def test_lanelet_map_layers(tmp_path):
    scn = read_scenario(write(tmp_path / "USA_Test-1_1_T-1.xml", scenario(straight_road())))
    m = lanelet_map(scn)
    lanes = {ln.id: ln for ln in m.lanes}
    np.testing.assert_allclose(lanes["1"].centerline, [[0, 1.75], [100, 1.75]])
    np.testing.assert_allclose(lanes["5"].centerline, [[100, 8.75], [0, 8.75]])  # westbound
    assert lanes["1"].successors == ["3"] and lanes["1"].left == "2" and lanes["1"].right is None
    assert lanes["2"].left is None  # 5 runs the other way: not a lane to change into
    assert lanes["1"].speed_limit == pytest.approx(13.4112)
    kinds = sorted(p.type for p in m.polygons)
    assert kinds == ["LANE"] * 5 + ["ROADBLOCK"] * 3
    # Roadblocks = same-direction neighbours: {1, 2}, {3, 4}, {5}; each of {1,2} / {3,4} is 100 m x 7 m.
    areas = sorted(shapely.Polygon(p.exterior).area for p in m.polygons if p.type == "ROADBLOCK")
    np.testing.assert_allclose(areas, [350.0, 700.0, 700.0], rtol=1e-6)
    assert all(p.exterior.dtype == np.float32 for p in m.polygons)


def test_geometric_intersection_rule_for_2018b(tmp_path):
    # a0 -> a eastbound and b0 -> b northbound cross in the box; r is a's sibling (same predecessor) that
    # crosses nothing; m1 and m2 merge into m3, overlapping each other, which is not an intersection.
    body = (rect_lanelet("a0", -20, 0, 1, 4, succ=["a", "r"])
            + rect_lanelet("a", 0, 10, 1, 4, pred=["a0"])
            + rect_lanelet("r", 0, 3, -2, 1, pred=["a0"])
            + lanelet("b0", [(6, -20), (6, 0)], [(9, -20), (9, 0)], succ=["b"])
            + lanelet("b", [(6, 0), (6, 10)], [(9, 0), (9, 10)], pred=["b0"])
            + rect_lanelet("m1", 100, 120, 0, 3, succ=["m3"])
            + rect_lanelet("m2", 100, 120, 1.5, 4.5, succ=["m3"])
            + rect_lanelet("m3", 120, 140, 0, 3, pred=["m1", "m2"]))
    m = lanelet_map(read_scenario(write(tmp_path / "x.xml", scenario(body))))
    kind = {p.id: p.type for p in m.polygons}
    assert {i for i, k in kind.items() if k == "LANE_CONNECTOR"} == {"a", "b", "r"}
    assert {i for i, k in kind.items() if k == "LANE"} == {"a0", "b0", "m1", "m2", "m3"}
    (ix,) = [p for p in m.polygons if p.type == "INTERSECTION"]
    # a + b + r - overlap (a and b share 3 x 3 m), plus the 3 m x 1 m notch below a between r and b, which the
    # junction closing fills (notches narrower than 4 m are paved in a real junction)
    assert shapely.Polygon(ix.exterior).area == pytest.approx(30 + 30 + 9 - 9 + 3, rel=1e-6)


def test_parse_2020a_signs_and_intersections(tmp_path):
    sign = ('<trafficSign id="50"><trafficSignElement><trafficSignID>R2-1</trafficSignID>'
            "<additionalValue>11.176</additionalValue></trafficSignElement>"
            "<position><point><x>0</x><y>0</y></point></position></trafficSign>")
    inter = ('<intersection id="60"><incoming id="61"><incomingLanelet ref="1"/><successorsStraight ref="3"/>'
             '<successorsLeft ref="4"/></incoming></intersection>')
    body = (rect_lanelet("1", 0, 100, 0, 3.5, succ=["3", "4"], signs=["50"])
            + rect_lanelet("3", 100, 120, 0, 3.5, pred=["1"])
            + lanelet("4", [(100, 3.5), (110, 13.5)], [(100, 0), (113.5, 13.5)], pred=["1"])
            + sign + obstacle("10", ego_xy(3), version="2020a") + inter)
    scn = read_scenario(write(tmp_path / "x.xml", scenario(body, version="2020a")))
    assert scn.version == "2020a" and [o.id for o in scn.obstacles] == ["10"]
    assert {x.id: x.speed_limit for x in scn.lanelets} == {"1": pytest.approx(11.176), "3": None, "4": None}
    assert scn.intersections == [["3", "4"]]
    m = lanelet_map(scn)
    assert {p.id for p in m.polygons if p.type == "LANE_CONNECTOR"} == {"3", "4"}
    assert [p.type for p in m.polygons].count("INTERSECTION") == 1


# --- smoothing ---------------------------------------------------------------------------------------
def test_smoothing_recovers_speed_and_heading_from_noisy_positions():
    rng = np.random.default_rng(0)
    n, v, h = 80, 12.0, 0.3
    t = np.arange(n) * 0.1
    xy = np.stack([v * t * np.cos(h), v * t * np.sin(h)], 1) + rng.normal(0, 0.05, (n, 2))
    ori = h + rng.normal(0, 0.03, n)
    out = cr.smooth_segment(xy, ori, 0.1, 9, 21, 2)
    inner = slice(10, -10)
    raw_acc = np.linalg.norm(np.diff(xy, 2, axis=0) / 0.01, axis=1)
    np.testing.assert_allclose(np.hypot(out[inner, 3], out[inner, 4]), v, atol=0.15)
    np.testing.assert_allclose(out[inner, 2], h, atol=0.02)
    assert np.abs(out[inner, 5:7]).max() < 0.5 < np.percentile(raw_acc, 50)  # raw 2nd differences are ~10 m/s^2
    truth = np.stack([v * t * np.cos(h), v * t * np.sin(h)], 1)
    assert np.abs(out[inner, 0:2] - truth[inner]).max() < np.abs(xy[inner] - truth[inner]).max()


def test_smoothing_of_a_standing_and_a_two_step_track():
    still = cr.smooth_segment(np.tile([3.0, 4.0], (30, 1)), np.full(30, 2.0), 0.1, 9, 21, 2)
    np.testing.assert_allclose(still[:, 0:2], np.tile([3.0, 4.0], (30, 1)), atol=1e-9)
    np.testing.assert_allclose(still[:, 3:7], 0.0, atol=1e-9)
    np.testing.assert_allclose(still[:, 2], 2.0)  # heading stays the recorded one
    two = cr.smooth_segment(np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros(2), 0.1, 9, 21, 2)
    np.testing.assert_allclose(two[:, 3], 10.0)  # finite differences below the filter's size


# --- windows, splits, samples ----------------------------------------------------------------------
def test_traffic_signature_ignores_the_planning_problem_and_number_formatting(tmp_path):
    a = write(tmp_path / "a.xml", scenario(straight_road(obstacle("10", ego_xy(5)), planning_problem(x=0))))
    b = write(tmp_path / "b.xml", scenario(straight_road(obstacle("10", ego_xy(5)), planning_problem(x=50))
                                           .replace("<exact>0</exact></time>", "<exact>0.0</exact></time>")))
    c = write(tmp_path / "c.xml", scenario(straight_road(obstacle("10", ego_xy(5, x0=6.0)))))
    assert traffic_signature(a) == traffic_signature(b) != traffic_signature(c)


def make_folder(root: Path) -> Path:
    root.mkdir()
    # AAA-1_1 and AAA-1_2: same traffic (vehicle 10); the others carry other vehicles (ids 11...), so no
    # vehicle's path recurs in two windows and they stay distinct windows
    for name, vid, x0 in [("USA_AAA-1_1_T-1", "10", 5.0), ("USA_AAA-1_2_T-1", "10", 5.0),
                          ("USA_AAA-2_1_T-1", "11", 6.0), ("USA_AAA-3_1_T-1", "12", 7.0),
                          ("USA_AAA-4_1_T-1", "13", 8.0), ("USA_BBB-1_1_T-1", "14", 9.0)]:
        pp = planning_problem(x=0 if name.endswith("1_T-1") else 30)
        write(root / f"{name}.xml", scenario(straight_road(obstacle(vid, ego_xy(70, x0=x0)), pp), benchmark=name))
    return root


def test_work_units_dedupe_and_split_by_window(tmp_path):
    root = make_folder(tmp_path / "cr")
    cfg = cfg_for(root, "data.commonroad.test_locations=[USA_BBB]", "data.commonroad.test_window_fraction=0.5")
    units = cr.work_units(cfg)
    assert sorted(u.window for u in units) == ["USA_AAA-1_1_T-1", "USA_AAA-2_1_T-1", "USA_AAA-3_1_T-1",
                                               "USA_AAA-4_1_T-1", "USA_BBB-1_1_T-1"]
    (first,) = [u for u in units if u.window == "USA_AAA-1_1_T-1"]
    assert [Path(f).name for f in first.files] == ["USA_AAA-1_1_T-1.xml", "USA_AAA-1_2_T-1.xml"]
    files = [f for u in units for f in u.files]
    assert len(files) == len(set(files)) == 6  # every file in exactly one window
    split = {u.window: u.split for u in units}
    assert split["USA_BBB-1_1_T-1"] == "test"
    assert sorted(s for w, s in split.items() if w.startswith("USA_AAA")) == ["test", "test", "train", "train"]
    assert cr.work_units(cfg) == units  # deterministic
    # max_files takes windows round-robin over locations, and does not change any window's split.
    few = cr.work_units(cfg_for(root, "data.commonroad.test_locations=[USA_BBB]",
                                "data.commonroad.test_window_fraction=0.5", "data.max_files=2"))
    assert [u.location for u in few] == ["USA_AAA", "USA_BBB"] and all(split[u.window] == u.split for u in few)


def test_unit_samples_on_a_small_file(tmp_path):
    root = make_folder(tmp_path / "cr")
    cfg = cfg_for(root, "data.commonroad.test_locations=[USA_BBB]", "data.commonroad.test_window_fraction=0.5")
    unit = [u for u in cr.work_units(cfg) if u.window == "USA_BBB-1_1_T-1"][0]
    report = SkipReport("raise")
    samples = list(cr.unit_samples(unit, cfg, report))
    # One 6.9 s track: t0 = 1.5, 2.0, 2.5 s fit 1.5 s of history and 4 s of future.
    assert [s.meta["t0"] for s in samples] == [1.5, 2.0, 2.5]
    s = samples[0]
    assert {k: s.meta[k] for k in ("source", "log", "ego_id", "split", "location")} == {
        "source": "commonroad", "log": "USA_BBB-1_1_T-1", "ego_id": "14", "split": "test", "location": "USA_BBB"}
    assert s.meta["ego"]["length"] == 4.5 and s.meta["ego"]["rear_axle_to_center"] == pytest.approx(1.461 * 4.5 / 5.176)
    np.testing.assert_allclose(s.expert[:, 0], 5.0 * np.arange(1, 9), atol=0.05)  # 10 m/s straight on
    np.testing.assert_allclose(s.expert[:, 1:], 0.0, atol=0.02)
    assert s.map.route_lane_ids[:2] == ["1", "3"] and s.instruction == "keep lane and go straight"


def test_short_tracks_are_counted_not_sampled(tmp_path):
    write(tmp_path / "USA_T-1_1_T-1.xml", scenario(straight_road(obstacle("10", ego_xy(40)))))  # 3.9 s
    cfg = cfg_for(tmp_path)
    report = SkipReport()
    assert list(cr.unit_samples(cr.work_units(cfg)[0], cfg, report)) == []
    assert report.counts == {"ego_track_too_short": 1}


# --- bad input: each gives a DataError naming the file and the field ---------------------------------
GOOD = scenario(straight_road(obstacle("10", ego_xy(3))))
BAD_CASES = {
    "malformed": (GOOD.replace("</lanelet>", "</lanelt>", 1), "xml", "malformed_xml"),
    "truncated": (GOOD[: len(GOOD) // 2], "xml", "malformed_xml"),
    "missing_bound": (GOOD.replace("<rightBound><point><x>0</x><y>0</y></point><point><x>100</x><y>0</y></point>"
                                   "</rightBound>", "", 1), "lanelet[id=1]/rightBound", "missing_element"),
    "missing_shape": (GOOD.replace("<shape>", "<form>").replace("</shape>", "</form>"), "obstacle[id=10]/shape",
                      "missing_element"),
    "nan": (GOOD.replace("<x>6.0</x>", "<x>nan</x>"), "obstacle[id=10]/trajectory/state[0]/position/point/x",
            "non_finite"),
    "inf": (GOOD.replace("<exact>0.0</exact></orientation>", "<exact>inf</exact></orientation>", 1),
            "obstacle[id=10]/initialState/orientation/exact", "non_finite"),
    "beyond_float32": (GOOD.replace("<x>6.0</x>", "<x>1e39</x>"),
                       "obstacle[id=10]/trajectory/state[0]/position/point/x", "non_finite"),
    "empty_network": (scenario(obstacle("10", ego_xy(3))), "lanelet", "empty_lanelet_network"),
    "zero_box": (GOOD.replace("<width>1.8</width>", "<width>0.0</width>"), "obstacle[id=10]/shape/rectangle/width",
                 "zero_size_box"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_names_file_and_field(tmp_path, case):
    text, field, reason = BAD_CASES[case]
    assert text != GOOD
    f = write(tmp_path / "USA_Bad-1_1_T-1.xml", text)
    with pytest.raises(DataError) as err:
        read_scenario(f)
    assert err.value.file == str(f) and err.value.field == field and err.value.reason == reason
    assert str(f) in str(err.value) and field in str(err.value)
    # Through the source: on_error=skip counts the reason and drops the file, raise stops.
    cfg = cfg_for(tmp_path)
    (unit,) = cr.work_units(cfg)
    report = SkipReport("skip")
    assert list(cr.unit_samples(unit, cfg, report)) == [] and report.counts == {reason: 1}
    with pytest.raises(DataError):
        list(cr.unit_samples(unit, cfg, SkipReport("raise")))


def test_bad_input_more_fields(tmp_path):
    dangling = GOOD.replace('<successor ref="3"/>', '<successor ref="99"/>', 1)
    with pytest.raises(DataError, match=r"lanelet\[id=1\]/successor@ref"):
        read_scenario(write(tmp_path / "a.xml", dangling))
    with pytest.raises(DataError, match="timeStepSize"):
        read_scenario(write(tmp_path / "b.xml", GOOD.replace('timeStepSize="0.1"', 'timeStepSize="x"')))
    crossed = scenario(lanelet("1", [(0, 0), (10, 3)], [(0, 3), (10, 0)]) + obstacle("10", ego_xy(3)))
    with pytest.raises(DataError, match=r"lanelet\[id=1\]/leftBound"):
        lanelet_map(read_scenario(write(tmp_path / "c.xml", crossed)))
    with pytest.raises(DataError, match="data.root"):
        cr.work_units(cfg_for(tmp_path / "nothing"))


# --- the real NGSIM files ----------------------------------------------------------------------------
REAL = ("USA_US101-15_1_T-1", "USA_Lanker-1_2_T-1")


_REAL_SAMPLES: dict[str, list] = {}  # built once for the tests below


@pytest.fixture
def real_samples(ngsim_dir):
    if not _REAL_SAMPLES:
        cfg = cfg_for(ngsim_dir)
        for name in REAL:
            unit = cr.CommonRoadUnit(name, (str(ngsim_dir / f"{name}.xml"),), cr.location_of(name), "train")
            _REAL_SAMPLES[name] = list(cr.unit_samples(unit, cfg, SkipReport("raise")))
    return _REAL_SAMPLES


def test_real_expert_stays_in_the_drivable_area(real_samples):
    for name, samples in real_samples.items():
        assert len(samples) > 30, name
        for s in samples:
            drivable = shapely.union_all([shapely.Polygon(p.exterior)
                                          for p in s.map.polygons_of(DRIVABLE_POLYGON_TYPES)])
            d = s.meta["ego"]["rear_axle_to_center"]
            centre = s.expert[:, :2] + d * np.stack([np.cos(s.expert[:, 2]), np.sin(s.expert[:, 2])], 1)
            assert shapely.contains_xy(drivable, centre[:, 0], centre[:, 1]).all(), s.key
            assert len(s.map.route) >= 2 and s.map.route_lane_ids and len(s.agents) > 0


def test_real_motion_is_sane_after_smoothing(real_samples):
    samples = [s for v in real_samples.values() for s in v]
    speed = np.concatenate([np.hypot(s.ego_history[:, 3], s.ego_history[:, 4]) for s in samples])
    accel = np.concatenate([np.hypot(s.ego_history[:, 5], s.ego_history[:, 6]) for s in samples])
    assert speed.min() >= 0 and speed.max() < 35.0  # US-101 traffic tops out near 30 m/s
    assert accel.max() < 8.0 and np.percentile(accel, 95) < 3.0
    # The expert's 0.5 s steps agree with the smoothed speed at t0 (no jumps from position noise).
    step = np.array([np.linalg.norm(s.expert[0, :2]) for s in samples])
    v0 = np.array([np.hypot(*s.ego_history[-1, 3:5]) for s in samples])
    assert np.percentile(np.abs(step - 0.5 * v0), 95) < 0.5
    # Lankershim has intersections (connector lanes), US-101 has none.
    kinds = {n: {p.type for s in v for p in s.map.polygons} for n, v in real_samples.items()}
    assert "LANE_CONNECTOR" in kinds["USA_Lanker-1_2_T-1"] and "LANE_CONNECTOR" not in kinds["USA_US101-15_1_T-1"]


def test_real_split_never_shares_a_window(ngsim_dir, tmp_path):
    root = tmp_path / "ngsim"
    root.mkdir()
    names = ["USA_US101-10_1_T-1", "USA_US101-10_2_T-1", "USA_US101-10_3_T-1", "USA_Lanker-1_1_T-1",
             "USA_Lanker-1_2_T-1", "USA_Peach-1_1_T-1"]
    for n in names:
        os.symlink(ngsim_dir / f"{n}.xml", root / f"{n}.xml")
    units = cr.work_units(cfg_for(root))
    windows = {u.window: u for u in units}
    assert len(windows) == len(units) == 5  # US101-10_1 and _3 carry the same traffic
    assert [Path(f).name for f in windows["USA_US101-10_1_T-1"].files] == ["USA_US101-10_1_T-1.xml",
                                                                           "USA_US101-10_3_T-1.xml"]
    assert windows["USA_Peach-1_1_T-1"].split == "test"
    files = [f for u in units for f in u.files]
    assert sorted(Path(f).name for f in files) == sorted(f"{n}.xml" for n in names)
    train = {f for u in units if u.split == "train" for f in u.files}
    test = {f for u in units if u.split == "test" for f in u.files}
    assert not train & test
