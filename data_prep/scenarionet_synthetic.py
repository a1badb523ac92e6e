"""ScenarioNet databases written by hand in the documented layout (MetaDrive's scenario description): `sd_*.pkl`
scenario dicts, `dataset_summary.pkl` (file name -> metadata) and `dataset_mapping.pkl` (file name -> folder), with
the quirks real exports have on request. What tests/test_scenarionet.py checks the source on and
benchmarks/bench_scenarionet.py scores the baselines on.

The road (global frame, metres): two eastbound lanes, right `in_r` at y = -1.75 and left `in_l` at y = +1.75,
3.5 m wide, from x = -150 to a junction at x = 0 ... 20, where their polygons stop; connectors `c_r`, `c_l`
(LANE_SURFACE_UNSTRUCTURE, no polygon, nuScenes' constant 100 km/h) cross it; `out_r`, `out_l` go on to x = 170.
No lane lists a neighbour (as nuScenes exports). The drivable area is a closed outline (nuScenes exports it as
closed ROAD_LINE_SOLID_SINGLE_WHITE rings): the road y = -3.5 ... 3.5 plus the junction square y = -10 ... 10,
whose corners no lane covers. A broken lane divider runs along y = 0.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

DT = 0.1
FRAMES = 101  # 10 s
LANE_W = 3.5
EGO_Y = -1.75
OUTLINE = [(-150, -3.5), (0, -3.5), (0, -10), (20, -10), (20, -3.5), (170, -3.5), (170, 3.5), (20, 3.5), (20, 10),
           (0, 10), (0, 3.5), (-150, 3.5), (-150, -3.5)]


def lane(x0, x1, y, *, kind="LANE_SURFACE_STREET", polygon=True, entry=(), exit=(), **extra) -> dict:
    xs = np.linspace(x0, x1, int(abs(x1 - x0)) + 1)
    feature = {"type": kind, "polyline": np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], axis=1),
               "entry_lanes": list(entry), "exit_lanes": list(exit), "left_neighbor": [], "right_neighbor": []}
    if polygon:
        lo, hi = y - LANE_W / 2, y + LANE_W / 2
        feature["polygon"] = np.array([(x0, lo), (x1, lo), (x1, hi), (x0, hi)], np.float64)
    return {**feature, **extra}


def road(connector_exits: bool = True) -> dict:
    """The module docstring's road; connector_exits=False: the connectors list no exit lanes."""
    conn = {"polygon": False, "kind": "LANE_SURFACE_UNSTRUCTURE", "speed_limit_kmh": 100}
    return {
        "in_r": lane(-150, 0, -1.75, exit=["c_r"]),
        "in_l": lane(-150, 0, 1.75, exit=["c_l"]),
        "c_r": lane(0, 20, -1.75, entry=["in_r"], exit=["out_r"] if connector_exits else [], **conn),
        "c_l": lane(0, 20, 1.75, entry=["in_l"], exit=["out_l"] if connector_exits else [], **conn),
        "out_r": lane(20, 170, -1.75, entry=["c_r"] if connector_exits else []),
        "out_l": lane(20, 170, 1.75, entry=["c_l"] if connector_exits else []),
        "boundary_0": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": np.array(OUTLINE, np.float64)},
        "divider": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.array([(-150, 0.0), (170, 0.0)])},
    }


def waymo_road(lane_width: float = 3.0) -> dict:
    """road() as Waymo exports it: the lanes carry no polygon, only a recorded width (left and right half-widths
    per centreline point)."""
    features = road()
    for fid in ("in_r", "in_l", "out_r", "out_l"):
        del features[fid]["polygon"]
        features[fid]["width"] = np.full((len(features[fid]["polyline"]), 2), lane_width / 2)
    return features


def track(xy, heading=0.0, *, kind="VEHICLE", length=4.5, width=1.9, valid=None) -> dict:
    xy = np.asarray(xy, np.float64)
    if xy.ndim == 1:
        xy = np.tile(xy, (FRAMES, 1))
    n = len(xy)
    velocity = np.zeros((n, 2))
    velocity[:-1] = np.diff(xy, axis=0) / DT  # ScenarioNet's nuScenes export: forward differences
    velocity[-1] = velocity[-2]
    return {"type": kind, "state": {
        "position": np.column_stack([xy, np.zeros(n)]).astype(np.float32),
        "heading": np.full(n, heading, np.float32),
        "velocity": velocity.astype(np.float32),
        "valid": np.ones(n, bool) if valid is None else np.asarray(valid, bool),
        "length": np.full((n, 1), length), "width": np.full((n, 1), width), "height": np.full((n, 1), 1.6)},
        "metadata": {"type": kind, "track_length": n}}


def ego_xy(speed=10.0, x0=-60.0) -> np.ndarray:
    t = np.arange(FRAMES) * DT
    return np.column_stack([x0 + speed * t, np.full(FRAMES, EGO_Y)])


def can_ego_xy(dropped: list[int], speed=10.0, x0=-60.0, can_hz=50.0) -> np.ndarray:
    """Every 5th message of a 50 Hz pose stream (ScenarioNet's nuScenes ego: `messages[::5]`) with the messages
    numbered `dropped` missing: each drop puts the poses after it 1 / can_hz later than their index says."""
    kept = np.setdiff1d(np.arange(5 * FRAMES + 5 * len(dropped) + 5), dropped)[::5][:FRAMES]
    return np.column_stack([x0 + speed * kept / can_hz, np.full(FRAMES, EGO_Y)])


def stopping_ego_xy(speed=10.0, x0=-60.0, stop_x=-5.5, decel=2.5) -> np.ndarray:
    """The ego at `speed` braking at `decel` to stand with its centre at `stop_x` (before the junction at x = 0)."""
    t = np.arange(FRAMES) * DT
    brake_x = stop_x - speed**2 / (2 * decel)
    t_brake = (brake_x - x0) / speed
    tau = np.clip(t - t_brake, 0.0, speed / decel)
    x = np.where(t < t_brake, x0 + speed * t, brake_x + speed * tau - decel * tau**2 / 2)
    return np.column_stack([x, np.full(FRAMES, EGO_Y)])


def red_light_scenario(name: str, green_from: int = 85) -> dict:
    """Waymo-style road() with the ego's connector c_r red until frame `green_from` (Waymo's LANE_STATE_* names)
    and the ego stopping before it; the left connector c_l green throughout."""
    sd = scenario(name, dataset="waymo", ego=stopping_ego_xy(), features=waymo_road())
    sd["dynamic_map_states"] = {
        "l_r": light("c_r", ["LANE_STATE_STOP"] * green_from + ["LANE_STATE_GO"] * (FRAMES - green_from)),
        "l_l": light("c_l", ["LANE_STATE_GO"] * FRAMES, stop_point=(0.0, -EGO_Y)),
    }
    return sd


def scenario(name, *, dataset="nuscenes", ego=None, ego_size=(4.08, 1.73), meta=None, features=None) -> dict:
    """Ego (sdc "ego", heading 0 along in_r), a car ahead in the left lane, a pedestrian standing at the
    junction corner (10, 8) and a cone beside the road, on road() (or the map `features`)."""
    tracks = {"ego": track(ego_xy() if ego is None else ego, length=ego_size[0], width=ego_size[1]),
              "car": track(np.column_stack([np.arange(FRAMES) * 1.0 - 40.0, np.full(FRAMES, 1.75)])),
              "ped": track((10.0, 8.0), kind="PEDESTRIAN", length=0.6, width=0.6),
              "cone": track((-30.0, -4.0), kind="TRAFFIC_CONE", length=0.4, width=0.4)}
    for tid, t in tracks.items():
        t["metadata"]["object_id"] = tid
    return {"id": name, "version": "test", "length": FRAMES, "tracks": tracks,
            "dynamic_map_states": {}, "map_features": road() if features is None else features,
            "metadata": {"ts": np.arange(FRAMES) * DT, "sdc_id": "ego", "dataset": dataset, "map": "boston-seaport",
                         "scenario_id": name, "coordinate": "right-handed", "metadrive_processed": False,
                         **(meta or {})}}


def light(lane_id: str, statuses: list, stop_point=(0.0, EGO_Y)) -> dict:
    """A dynamic_map_states entry: the light controlling `lane_id`, one status per frame."""
    return {"type": "TRAFFIC_LIGHT", "lane": lane_id, "stop_point": [*stop_point, 0.0],
            "state": {"object_state": list(statuses)},
            "metadata": {"type": "TRAFFIC_LIGHT", "track_length": len(statuses), "object_id": lane_id}}


def write_database(folder: Path, scenarios: list[dict], subfolder: str = "") -> Path:
    """sd_<id>.pkl per scenario (under `subfolder`, as a combined database maps them), the summary and mapping."""
    (folder / subfolder).mkdir(parents=True, exist_ok=True)
    summary, mapping = {}, {}
    for sd in scenarios:
        name = f"sd_{sd['metadata']['dataset']}_test_{sd['id']}.pkl"
        (folder / subfolder / name).write_bytes(pickle.dumps(sd))
        summary[name], mapping[name] = dict(sd["metadata"]), subfolder
    (folder / "dataset_summary.pkl").write_bytes(pickle.dumps(summary))
    (folder / "dataset_mapping.pkl").write_bytes(pickle.dumps(mapping))
    return folder


def file_of(folder: Path, sd: dict, subfolder: str = "") -> Path:
    return folder / subfolder / f"sd_{sd['metadata']['dataset']}_test_{sd['id']}.pkl"
