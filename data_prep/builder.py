"""Global scenes -> Samples: everything in the ego's rear-axle frame at t0, NAVSIM-shaped.

A source (CommonRoad/NGSIM, highway-env) fills a GlobalScene: tracks on one 10 Hz timeline, box centres,
global frame, and the map without a route. `build_sample(scene, ego, t0)` then makes one Sample:

- frame: origin at the ego's rear axle at t0 (rear axle = centre - rear_axle_to_center * (cos h, sin h)),
  x along its heading, y to its left.
- ego_history (4, 7) at t0 - 1.5, -1.0, -0.5, 0 s and expert (8, 3) at t0 + 0.5 ... 4.0 s: rear-axle
  poses. The history's velocity and acceleration are the REAR AXLE's (carried over from the box centre
  as a rigid body, with the heading rate from the track's headings) and are expressed in the sample frame
  (the ego frame at t0) for every history row, as pipeline.scene specifies. NAVSIM's EgoStatus gives each
  history frame's velocity in that frame's own body frame instead; at t0 the two coincide, and for an
  earlier row i the NAVSIM value is `rotate(v_i, -heading_i)` (data_prep.geometry.rotate).
- agents: every other track that comes within `radius_m` of the ego's centre at t0 during t0 ... t0 + 5 s;
  51 frames (AGENT_FRAMES), box centre, heading, velocity in the sample frame; frames where the track is not
  recorded, or past the end of the recording, are invalid (and zero).
- map: polygons and lanes within `radius_m` of the ego centre (whole objects, as NAVSIM's drivable map
  keeps them), plus the route's lanes and any polygon the route crosses; lane topology cut to the kept lanes.
- red lights: the scene's lanes whose light is red at t0 and that the sample's map holds (map.red_lights).
- route, command, instruction: data_prep.route (matched lanes t0 - 1.5 ... t0 + 4 s, extended along
  successors; NAVSIM's 20 m / 2 m command rule; words from route facts only).
- meta: source, log, ego_id, t0 (s), location, ego (EgoParams as a dict). The source adds "split".
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import shapely

from data_prep import route as routing
from data_prep.geometry import points_to_local, poses_to_local, rotate
from pipeline.config import RenderConfig
from pipeline.scene import (
    AGENT_DT,
    AGENT_FRAMES,
    AGENT_TYPES,
    COMMAND_UNKNOWN,
    FUTURE_STEPS,
    HISTORY_STEPS,
    LANE_POLYGON_TYPES,
    PLAN_DT,
    Agents,
    EgoParams,
    Lane,
    MapData,
    MapPolygon,
    Sample,
)

MAP_RADIUS_M = 100.0  # NAVSIM's drivable-map radius around the ego centre
PLAN_STRIDE = round(PLAN_DT / AGENT_DT)  # 5 timeline frames per 0.5 s
HISTORY_FRAMES = (HISTORY_STEPS - 1) * PLAN_STRIDE  # 15: frames before t0 the ego must be recorded
FUTURE_FRAMES = FUTURE_STEPS * PLAN_STRIDE  # 40: frames after t0 the ego must be recorded
CAMERA_FRAMES = (-PLAN_STRIDE, 0)  # cameras at t0 - 0.5 s and t0
_PACIFICA = EgoParams()
MAP_GRID_M = 1e-3  # map polygon vertices are snapped to this grid


@dataclass
class Track:
    token: str
    type: str  # one of pipeline.scene.AGENT_TYPES
    length: float
    width: float
    height: float
    states: np.ndarray  # (T, 7) float64, global frame, box centre: x, y, heading, vx, vy, ax, ay
    valid: np.ndarray  # (T,) bool


@dataclass
class GlobalScene:
    source: str
    log: str  # traffic window / episode id
    tracks: list[Track]
    map: MapData  # global frame; route / route_lane_ids / red_lights empty: the builder derives them
    dt: float = 0.1
    location: str = ""
    red_lights: dict[str, np.ndarray] = field(default_factory=dict)  # lane id -> (T,) bool: its light is red
    _index: Any = field(default=None, init=False, repr=False, compare=False)  # built once, on first use


def ego_params_from_box(length: float, width: float, height: float = _PACIFICA.height) -> EgoParams:
    """Ego geometry for a recorded vehicle's box: length/width/height as given; rear_axle_to_center and
    wheel_base scaled with the length from the Chrysler Pacifica's ratios (1.461 / 5.176 and 3.089 / 5.176)."""
    k = length / _PACIFICA.length
    return EgoParams(length=length, width=width, height=height,
                     rear_axle_to_center=_PACIFICA.rear_axle_to_center * k, wheel_base=_PACIFICA.wheel_base * k)


def map_polygons(geometry: shapely.Geometry, base_id: str, kind: str, min_area: float = 1e-3) -> list[MapPolygon]:
    """MapPolygons of a (multi)polygon: one per part, holes filled (MapPolygon holds an outer ring only), each
    valid as the float32 ring it is stored as. The geometry is first snap-rounded to MAP_GRID_M, so that no
    vertex lies closer to another part of its ring than float32 rounding (here or in a sample's frame) could
    bridge; a ring that rounding still pinches is split. Parts are named base_id/k when there are several."""
    rings = []
    for part in _polygon_parts(shapely.set_precision(geometry, MAP_GRID_M), min_area):
        ring = np.asarray(part.exterior.coords, np.float32)
        if shapely.Polygon(ring).is_valid:
            rings.append(ring)
        else:
            rings += [np.asarray(q.exterior.coords, np.float32)
                      for q in _polygon_parts(shapely.make_valid(shapely.Polygon(ring)), min_area)]
    return [MapPolygon(base_id if len(rings) == 1 else f"{base_id}/{k}", kind, r) for k, r in enumerate(rings)]


def _polygon_parts(geometry: shapely.Geometry, min_area: float) -> list[shapely.Polygon]:
    parts = shapely.get_parts(geometry)
    return [g for g in parts if shapely.get_type_id(g) == shapely.GeometryType.POLYGON and g.area > min_area]


def box_corners(states: np.ndarray, length: float, width: float) -> np.ndarray:
    """(F, >=3) box-centre states x, y, heading -> (F, 4, 2) corners front-left, rear-left, rear-right, front-right."""
    u = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], axis=1)
    n = np.stack([-u[:, 1], u[:, 0]], axis=1)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64) * [length / 2, width / 2]
    return states[:, None, 0:2] + signs[None, :, 0:1] * u[:, None] + signs[None, :, 1:2] * n[:, None]


def rear_axle_states(centre: np.ndarray, rear_axle_to_center: float, dt: float) -> np.ndarray:
    """(F, 7) consecutive box-centre states (global) -> the rear axle's, as a rigid body:
    p_r = p_c - d u,  v_r = v_c - w d n,  a_r = a_c + w^2 d u - w' d n,  u = (cos h, sin h), n = (-sin h, cos h),
    w = dh/dt from the headings (central differences)."""
    h = np.unwrap(centre[:, 2])
    w = np.gradient(h, dt)
    dw = np.gradient(w, dt)
    d = rear_axle_to_center
    u = np.stack([np.cos(h), np.sin(h)], axis=1)
    n = np.stack([-np.sin(h), np.cos(h)], axis=1)
    out = centre.copy()
    out[:, 0:2] = centre[:, 0:2] - d * u
    out[:, 3:5] = centre[:, 3:5] - (w * d)[:, None] * n
    out[:, 5:7] = centre[:, 5:7] + (w**2 * d)[:, None] * u - (dw * d)[:, None] * n
    return out


class _SceneIndex:
    """Per-scene arrays built once: stacked tracks, shapely map geometry, the lane graph."""

    def __init__(self, scene: GlobalScene):
        lengths = {t.states.shape[0] for t in scene.tracks} | {t.valid.shape[0] for t in scene.tracks}
        if len(lengths) != 1:
            raise ValueError(f"{scene.log}: tracks must share one timeline, got lengths {sorted(lengths)}")
        self.states = np.stack([t.states for t in scene.tracks]).astype(np.float64)  # (N, T, 7)
        self.valid = np.stack([t.valid for t in scene.tracks]).astype(bool)  # (N, T)
        bad = sorted(k for k, red in scene.red_lights.items() if np.shape(red) != (self.valid.shape[1],))
        if bad:
            raise ValueError(f"{scene.log}: red_lights of lanes {bad[:5]} must be ({self.valid.shape[1]},) bool, one "
                             "per timeline frame")
        self.types = np.array([AGENT_TYPES.index(t.type) for t in scene.tracks], np.int8)
        self.size = np.array([[t.length, t.width, t.height] for t in scene.tracks], np.float64)
        self.polygon_geoms = np.array([shapely.Polygon(np.asarray(p.exterior, np.float64)) for p in scene.map.polygons],
                                      dtype=object)
        self.lane_lines = np.array([shapely.LineString(np.asarray(ln.centerline, np.float64))
                                    for ln in scene.map.lanes], dtype=object)
        self.graph = routing.LaneGraph(scene.map)
        self.polygon_points = _Stacked([p.exterior for p in scene.map.polygons])
        self.lane_points = _Stacked([ln.centerline for ln in scene.map.lanes])


class _Stacked:
    """Many small (P, 2) arrays in one, so a sample transforms them all with one matrix product."""

    def __init__(self, arrays: list[np.ndarray]):
        self.points = np.concatenate([np.asarray(a, np.float64) for a in arrays]) if arrays else np.zeros((0, 2))
        self.splits = np.cumsum([len(a) for a in arrays])[:-1]

    def to_local(self, origin: np.ndarray) -> list[np.ndarray]:
        return np.split(points_to_local(self.points, origin).astype(np.float32), self.splits)


def _index(scene: GlobalScene) -> _SceneIndex:
    if scene._index is None:
        scene._index = _SceneIndex(scene)
    return scene._index


def build_sample(scene: GlobalScene, ego: int, t0: int, *, ego_params: EgoParams | None = None,
                 render: RenderConfig | None = None, radius_m: float = MAP_RADIUS_M) -> Sample:
    """One Sample for track `ego` at timeline index `t0`. Needs the ego valid over [t0 - 15, t0 + 40].
    ego_params default: `ego_params_from_box` of the ego track's box."""
    if abs(scene.dt - AGENT_DT) > 1e-9:
        raise ValueError(f"{scene.log}: scene dt must be {AGENT_DT} s (the 10 Hz timeline), got {scene.dt}")
    idx = _index(scene)
    track = scene.tracks[ego]
    window = np.arange(t0 - HISTORY_FRAMES, t0 + FUTURE_FRAMES + 1)
    if window[0] < 0 or window[-1] >= len(track.valid) or not track.valid[window].all():
        raise ValueError(f"{scene.log}: track {track.token} is not recorded over t0 {t0} - {HISTORY_FRAMES} ... "
                         f"t0 + {FUTURE_FRAMES}")
    params = ego_params or ego_params_from_box(track.length, track.width, track.height)
    centre = idx.states[ego, window]
    rear = rear_axle_states(centre, params.rear_axle_to_center, scene.dt)
    now = HISTORY_FRAMES
    origin = rear[now, :3].copy()
    centre_now = centre[now, :2]

    history = np.empty((HISTORY_STEPS, 7))
    rows = rear[0 : now + 1 : PLAN_STRIDE]
    history[:, 0:3] = poses_to_local(rows[:, 0:3], origin)
    history[:, 3:5] = rotate(rows[:, 3:5], -origin[2])
    history[:, 5:7] = rotate(rows[:, 5:7], -origin[2])
    expert = poses_to_local(rear[now + PLAN_STRIDE :: PLAN_STRIDE, 0:3], origin)

    route = routing.build_route(idx.graph, centre[:, :2], centre[:, 2], np.hypot(centre[:, 3], centre[:, 4]), now)
    route_local = points_to_local(route.xy, origin) if route is not None else np.zeros((0, 2))
    command = routing.navsim_command(route_local, np.zeros(3)) if route is not None else COMMAND_UNKNOWN
    words = routing.instruction(command, route.lane_change if route else None,
                                route.intersection_turn if route else None)

    agent_ids = _nearby_agents(idx, ego, t0, centre_now, radius_m)
    map_data = _local_map(scene.map, idx, origin, centre_now, radius_m, route, route_local)
    map_data.red_lights = _red_lights(scene, t0, map_data)
    sample = Sample(
        ego_history=history.astype(np.float32),
        command=command,
        instruction=words,
        expert=expert.astype(np.float32),
        agents=_agents(scene, idx, agent_ids, t0, origin),
        map=map_data,
        cameras=None,
        meta={"source": scene.source, "log": scene.log, "ego_id": track.token, "t0": float(t0 * scene.dt),
              "location": scene.location, "ego": asdict(params)},
    )
    if render is not None and render.enabled:
        sample.cameras = _render(scene, map_data, agent_ids, rear, now, t0, origin, render)
    return sample


def agents_near(scene: GlobalScene, ego: int, t0: int, ego_params: EgoParams, radius_m: float = MAP_RADIUS_M) -> Agents:
    """The agents a Sample of track `ego` at t0 holds (build_sample's), without the rest of the Sample: for scoring
    what happened after t0 when the Sample itself was built before it was known (the closed loop)."""
    idx = _index(scene)
    x, y, h = idx.states[ego, t0, :3]
    d = ego_params.rear_axle_to_center
    origin = np.array([x - d * np.cos(h), y - d * np.sin(h), h])  # build_sample's frame: the rear axle at t0
    return _agents(scene, idx, _nearby_agents(idx, ego, t0, np.array([x, y]), radius_m), t0, origin)


def _frames(t0: int, total: int) -> tuple[np.ndarray, np.ndarray]:
    """Timeline indices of the 51 agent frames (clipped) and which of them exist in the recording."""
    frames = t0 + np.arange(AGENT_FRAMES)
    inside = frames < total
    return np.minimum(frames, total - 1), inside


def _nearby_agents(idx: _SceneIndex, ego: int, t0: int, centre: np.ndarray, radius_m: float) -> np.ndarray:
    frames, inside = _frames(t0, idx.valid.shape[1])
    valid = idx.valid[:, frames] & inside
    dist = np.linalg.norm(idx.states[:, frames, 0:2] - centre, axis=-1)
    near = (valid & (dist <= radius_m)).any(axis=1)
    near[ego] = False
    return np.flatnonzero(near)


def _agents(scene: GlobalScene, idx: _SceneIndex, ids: np.ndarray, t0: int, origin: np.ndarray) -> Agents:
    if len(ids) == 0:
        return Agents.empty()
    frames, inside = _frames(t0, idx.valid.shape[1])
    valid = idx.valid[np.ix_(ids, frames)] & inside
    raw = idx.states[np.ix_(ids, frames)]
    states = np.zeros((len(ids), AGENT_FRAMES, 5))
    states[..., 0:3] = poses_to_local(raw[..., 0:3], origin)
    states[..., 3:5] = rotate(raw[..., 3:5], -origin[2])
    states[~valid] = 0.0
    return Agents(
        tokens=[scene.tracks[i].token for i in ids],
        types=idx.types[ids].copy(),
        size=idx.size[ids].astype(np.float32),
        states=states.astype(np.float32),
        valid=valid,
    )


def _local_map(global_map: MapData, idx: _SceneIndex, origin: np.ndarray, centre: np.ndarray, radius_m: float,
               route: routing.Route | None, route_local: np.ndarray) -> MapData:
    here = shapely.Point(centre)
    route_line = shapely.LineString(route.xy) if route is not None and len(route.xy) >= 2 else None
    route_ids = set(route.lane_ids) if route is not None else set()
    lane_keep = shapely.dwithin(idx.lane_lines, here, radius_m) if len(idx.lane_lines) else np.zeros(0, bool)
    poly_keep = shapely.dwithin(idx.polygon_geoms, here, radius_m) if len(idx.polygon_geoms) else np.zeros(0, bool)
    if route_line is not None and len(idx.polygon_geoms):
        poly_keep |= shapely.intersects(idx.polygon_geoms, route_line)
    kept_lanes = {ln.id for ln, k in zip(global_map.lanes, lane_keep) if k} | route_ids
    kept_lanes |= {p.id for p, k in zip(global_map.polygons, poly_keep) if k and p.type in LANE_POLYGON_TYPES}
    keep = [p.id in kept_lanes if p.type in LANE_POLYGON_TYPES else k for p, k in zip(global_map.polygons, poly_keep)]
    polygons = [MapPolygon(p.id, p.type, ring)
                for p, k, ring in zip(global_map.polygons, keep, idx.polygon_points.to_local(origin)) if k]
    lanes = [
        Lane(
            id=ln.id,
            centerline=line,
            successors=[s for s in ln.successors if s in kept_lanes],
            left=ln.left if ln.left in kept_lanes else None,
            right=ln.right if ln.right in kept_lanes else None,
            speed_limit=ln.speed_limit,
        )
        for ln, line in zip(global_map.lanes, idx.lane_points.to_local(origin))
        if ln.id in kept_lanes
    ]
    return MapData(polygons=polygons, lanes=lanes, route=route_local.astype(np.float32),
                   route_lane_ids=list(route.lane_ids) if route is not None else [])


def _red_lights(scene: GlobalScene, t: int, map_data: MapData) -> list[str]:
    """The lanes of `map_data` whose light is red at timeline frame t."""
    if not scene.red_lights:  # most sources record none
        return []
    lanes = {ln.id for ln in map_data.lanes} | {p.id for p in map_data.polygons if p.type in LANE_POLYGON_TYPES}
    return sorted(k for k, red in scene.red_lights.items() if red[t] and k in lanes)


def _render(scene: GlobalScene, map_data: MapData, agent_ids: np.ndarray, rear: np.ndarray, now: int, t0: int,
            origin: np.ndarray, render: RenderConfig) -> np.ndarray:
    from data_prep.cameras import CameraFrame, render_cameras  # only needed when rendering

    idx = _index(scene)
    frames = []
    for offset in CAMERA_FRAMES:
        t = t0 + offset
        seen = agent_ids[idx.valid[agent_ids, t]]
        boxes = np.zeros((len(seen), 6))
        boxes[:, 0:3] = poses_to_local(idx.states[seen, t, 0:3], origin)
        boxes[:, 3:6] = idx.size[seen]
        frames.append(CameraFrame(ego_pose=poses_to_local(rear[now + offset, 0:3], origin), boxes=boxes,
                                  types=idx.types[seen].copy(), red_lights=_red_lights(scene, t, map_data)))
    return render_cameras(map_data, frames, render)
