"""One NAVSIM scene (a 14-frame window of a log) -> Sample, in the current frame's rear-axle frame.

What the metric cache gives NAVSIM's scorer, rebuilt from the log and the map (navsim_pdms.md §5):
- agents: the boxes of the current and the 10 future frames (t = 0 ... 5 s). Each box is put into the global
  frame with its own frame's rear-axle pose (yaw only, as NAVSIM's `annotations_to_detection_tracks`), then
  into the current frame; velocities likewise (agents only; static classes get 0). Tracks are grouped by
  track token and interpolated to 10 Hz (51 frames) by `interpolate_track`; class and size come from the
  track's first appearance in those frames.
- map: PDMDrivableMap's polygons within 100 m of the ego centre, their lanes' centrelines and topology, and
  the route (data_prep.nuplan_route).
- ego: history = frames 0-3 (rear-axle poses relative to the current one; velocities and accelerations, logged
  in each frame's body frame, rotated into the current frame as the Sample's convention requires), expert =
  the rear-axle poses of frames 4-11 (0.5 ... 4.0 s), command = the current frame's `driving_command`.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import shapely

from data_prep.geometry import points_to_local, poses_to_local, rotate, wrap_angle
from data_prep.navsim_cameras import load_cameras
from data_prep.navsim_logs import CURRENT, FRAME_DT, Frame
from data_prep.nuplan_map import NuplanMap
from data_prep.nuplan_route import intersection_turn, plan_route
from data_prep.route import instruction
from pipeline.config import RenderConfig
from pipeline.errors import DataError
from pipeline.pdms.observation import interpolate_track
from pipeline.scene import (
    AGENT_DT,
    AGENT_FRAMES,
    FUTURE_STEPS,
    HISTORY_STEPS,
    LANE_POLYGON_TYPES,
    Agents,
    EgoParams,
    Lane,
    MapData,
    MapPolygon,
    Sample,
)

MAP_RADIUS = 100.0  # metres around the ego centre, as the metric cache
OBSERVED = slice(CURRENT, None)  # current + 10 future frames


def ego_center(pose: np.ndarray, ego: EgoParams) -> np.ndarray:
    return pose[:2] + ego.rear_axle_to_center * np.array([np.cos(pose[2]), np.sin(pose[2])])


def ego_footprint(pose: np.ndarray, ego: EgoParams) -> shapely.Geometry:
    c = ego_center(pose, ego)
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [ego.length / 2, ego.width / 2]
    return shapely.Polygon(c + rotate(corners, pose[2]))


def ego_history(window: list[Frame]) -> np.ndarray:
    origin = window[CURRENT].pose
    frames = window[CURRENT + 1 - HISTORY_STEPS:CURRENT + 1]
    out = np.zeros((HISTORY_STEPS, 7))
    out[:, :3] = poses_to_local(np.array([f.pose for f in frames]), origin)
    for i, f in enumerate(frames):
        out[i, 3:7] = rotate(f.dynamics.reshape(2, 2), f.pose[2] - origin[2]).reshape(4)
    return out.astype(np.float32)


def expert(window: list[Frame]) -> np.ndarray:
    future = window[CURRENT + 1:CURRENT + 1 + FUTURE_STEPS]
    return poses_to_local(np.array([f.pose for f in future]), window[CURRENT].pose).astype(np.float32)


def observed_agents(window: list[Frame]) -> Agents:
    origin = window[CURRENT].pose
    tracks: dict[str, list] = {}  # token -> [type, size, [(t, x, y, heading, vx, vy), ...]]
    for k, f in enumerate(window[OBSERVED]):
        if not len(f.boxes):
            continue
        xy = points_to_local(rotate(f.boxes[:, :2], f.pose[2]) + f.pose[:2], origin)
        heading = wrap_angle(f.boxes[:, 6] + f.pose[2] - origin[2])
        vel = rotate(f.velocities, f.pose[2] - origin[2])
        for j, token in enumerate(f.track_tokens):
            track = tracks.setdefault(token, [int(f.types[j]), f.boxes[j, 3:6], []])
            track[2].append((k * FRAME_DT, xy[j, 0], xy[j, 1], heading[j], vel[j, 0], vel[j, 1]))
    if not tracks:
        return Agents.empty(AGENT_FRAMES)
    query = np.arange(AGENT_FRAMES) / round(1.0 / AGENT_DT)  # exact multiples of 0.1 s
    states, valid = [], []
    for _, _, rows in tracks.values():
        rows = np.array(rows)
        s, v = interpolate_track(rows[:, 0], rows[:, 1:], query)
        states.append(s)
        valid.append(v)
    return Agents(
        tokens=list(tracks),
        types=np.array([t[0] for t in tracks.values()], np.int8),
        size=np.array([t[1] for t in tracks.values()], np.float32),
        states=np.array(states, np.float32),
        valid=np.array(valid, bool),
    )


def _parts(geom: shapely.Geometry) -> list[shapely.Geometry]:
    return list(geom.geoms) if shapely.get_type_id(geom) == 6 else [geom]


def scene_map(nmap: NuplanMap, frame: Frame, log: Path, ego: EgoParams) -> tuple[MapData, str | None]:
    """Drivable-area polygons, lanes and route of the current frame, in its rear-axle frame, and which way the
    route turns at the intersection ahead (if any)."""
    missing = [b for b in frame.roadblock_ids if nmap.block(b) is None]
    if missing:
        raise DataError(log, f"frames[{frame.index}].roadblock_ids", f"roadblock ids present in {nmap.path} "
                        f"(missing: {missing[:5]})", reason="navsim: route not in map")
    origin = frame.pose
    route = plan_route(nmap, frame.roadblock_ids, origin, ego_footprint(origin, ego))
    if len(route.centerline) < 2:
        raise DataError(log, f"frames[{frame.index}].roadblock_ids", "a route with lane polygons and baselines "
                        f"in {nmap.path}", reason="navsim: no route centreline")
    polygons, lanes = [], []
    for obj_id, kind, geom in nmap.drivable_polygons(ego_center(origin, ego), MAP_RADIUS):
        for part in _parts(geom):
            exterior = points_to_local(shapely.get_coordinates(part.exterior), origin)
            polygons.append(MapPolygon(obj_id, kind, exterior.astype(np.float32)))
        if kind in LANE_POLYGON_TYPES:
            lane = nmap.lanes[obj_id]
            lanes.append(Lane(obj_id, points_to_local(lane.baseline, origin).astype(np.float32), list(lane.successors),
                              lane.left, lane.right, lane.speed_limit))
    kept = {p.id for p in polygons}
    map_data = MapData(polygons, lanes, points_to_local(route.centerline, origin).astype(np.float32), route.lane_ids,
                       red_lights=[lane for lane in frame.red_lights if lane in kept])
    return map_data, intersection_turn(nmap, route, origin)


def build_sample(window: list[Frame], nmap: NuplanMap, *, log: Path, blobs: Path, render: RenderConfig | None,
                 meta: dict) -> Sample:
    """`meta` holds the keys the caller knows (source, log, ego_id, t0, split, location); the scene token and
    the ego parameters are added here."""
    current = window[CURRENT]
    ego = EgoParams()
    map_data, turn = scene_map(nmap, current, log, ego)
    cameras = None
    if render is not None and render.enabled:
        cameras = load_cameras(blobs, [window[CURRENT - 1], current], render)
    return Sample(
        ego_history=ego_history(window),
        command=current.command,
        instruction=instruction(current.command, None, turn),
        expert=expert(window),
        agents=observed_agents(window),
        map=map_data,
        cameras=cameras,
        meta={**meta, "token": current.token, "ego": asdict(ego)},
    )
