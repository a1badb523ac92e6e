"""PDM-Closed, the rule-based planner whose rollout normalises ego progress (navsim_pdms.md §13).

Three paths (the route centreline and copies offset 1 m to either side) times five IDM target speeds
(0.2 ... 1.0 of the starting lane's speed limit, 15 m/s where it has none) give 15 proposals of 4 s. Each
follows IDM towards the nearest object ahead in its driving corridor, re-chosen every 0.2 s, in PDM's own
forecast: the t0 objects within 100 m, moved at constant velocity along their heading (0.2 s resolution),
ignoring whatever overlaps the ego at t0. The 15 are simulated and scored by the same LQR + bicycle and
PDM scorer against that forecast, and the best one is the reference.

As in NAVSIM, the leading-agent state of the very first IDM step is unset (zero progress), so every
proposal brakes at the IDM limit for 0.1 s before the first leader update; this is reproduced.

Traffic lights: the on-route lane connectors whose light is red at t0 (ScoringScene.red_lights) are static
obstacles in every forecast frame, leading-agent candidates like the objects: a red light is a stop line at the
connector's near edge, for the rest of the rollout. One the ego's footprint already lies wholly inside at t0 is
ignored (the ego is in the junction and clears it); one it only overlaps stays. They are not objects of the
scored forecast: NAVSIM's collision and TTC checks skip its red-light tokens.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import shapely
import shapely.ops

from pipeline.pdms import constants as C
from pipeline.pdms.aggregate import batch_scores
from pipeline.pdms.comfort import ComfortFilters
from pipeline.pdms.geometry import box_corners, ego_footprint, normalize_angle
from pipeline.pdms.interpolation import linear_interpolate
from pipeline.pdms.metrics import evaluate
from pipeline.pdms.observation import Objects
from pipeline.pdms.scoring_scene import ScoringScene
from pipeline.pdms.simulation import simulate
from pipeline.scene import AGENT_TYPES, LANE_POLYGON_TYPES, EgoParams, MapData


class Path:
    """A polyline with headings, interpolated by arc length (PDM's PDMPath)."""

    def __init__(self, xy: np.ndarray, heading: np.ndarray):
        self.states = np.column_stack([xy, np.unwrap(heading)])
        self.progress = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        self.line = shapely.LineString(xy)
        self.length = float(self.progress[-1])

    @staticmethod
    def from_points(xy: np.ndarray) -> Path:
        """Route points -> path; headings by central differences, repeated points dropped."""
        xy = np.asarray(xy, np.float64)
        keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-6])
        xy = xy[keep]
        if len(xy) < 2:
            raise ValueError("a path needs at least two distinct points")
        d = np.gradient(xy, axis=0)
        return Path(xy, np.arctan2(d[:, 1], d[:, 0]))

    def offset(self, lateral: float) -> Path:
        """The parallel path `lateral` metres to the left (PDM's parallel_discrete_path)."""
        h = self.states[:, 2]
        xy = self.states[:, :2] + lateral * np.column_stack([np.cos(h + np.pi / 2), np.sin(h + np.pi / 2)])
        return Path(xy, h)

    def interpolate(self, distance: np.ndarray) -> np.ndarray:
        """(M,) arc lengths -> (M, 3) poses, clipped to the path."""
        d = np.clip(np.asarray(distance, np.float64), 1e-5, self.length)
        out = linear_interpolate(self.progress, self.states, d)
        out[:, 2] = normalize_angle(out[:, 2])
        return out

    def project(self, points: np.ndarray) -> np.ndarray:
        return shapely.line_locate_point(self.line, shapely.points(points))


def forecast_objects(scene: ScoringScene) -> Objects:
    """PDM-Closed's observation: t0 objects near the ego, extrapolated at constant velocity (§13)."""
    objects = scene.objects
    frames = C.OBSERVATION_FRAMES
    ego_corners, ego_center = ego_footprint(scene.ego_state, scene.ego.length, scene.ego.width,
                                            scene.ego.rear_axle_to_center)
    at_t0 = np.flatnonzero(objects.valid[:, 0])
    distance = np.hypot(*(objects.poses[at_t0, 0, :2] - ego_center).T)
    at_t0, distance = at_t0[distance <= C.MAP_RADIUS_M], distance[distance <= C.MAP_RADIUS_M]
    chosen = []
    type_names = np.array(AGENT_TYPES)[objects.types[at_t0]]
    for name, limit in list(C.PDM_MAX_OBJECTS.items()) + [(None, C.PDM_MAX_STATIC_OBJECTS)]:
        mask = (type_names == name) if name else ~objects.is_agent[at_t0]
        chosen.extend(at_t0[mask][np.argsort(distance[mask], kind="stable")][:limit])
    chosen = np.array(sorted(chosen), np.int64)

    pose0 = objects.poses[chosen, 0]
    velocity0 = objects.velocity[chosen, 0]
    speed = np.hypot(velocity0[:, 0], velocity0[:, 1])
    forward = np.abs(normalize_angle(pose0[:, 2] - np.arctan2(velocity0[:, 1], velocity0[:, 0]))) < np.pi / 2
    heading = np.where(forward, pose0[:, 2], normalize_angle(pose0[:, 2] + np.pi))
    moving = objects.is_agent[chosen]
    dxy = np.where(moving[:, None], np.column_stack([np.cos(heading), np.sin(heading)]) * speed[:, None], 0.0)
    # frame k shows the forecast of sample 2 * (k // 2), i.e. (k // 2) * 0.2 s ahead
    delta = (np.arange(frames) // C.PDM_FORECAST_STEP * C.PDM_FORECAST_STEP * C.DT)
    poses = np.repeat(pose0[:, None], frames, axis=1)
    poses[..., :2] += delta[None, :, None] * dxy[:, None]

    corners0 = box_corners(pose0[:, :2], pose0[:, 2], objects.length[chosen] / 2, objects.width[chosen] / 2)
    ego_polygon = shapely.Polygon(ego_corners)
    collided = shapely.intersects(ego_polygon, shapely.polygons(corners0)) if len(chosen) else np.zeros(0, bool)
    return Objects(
        tokens=[objects.tokens[i] for i in chosen], types=objects.types[chosen],
        length=objects.length[chosen], width=objects.width[chosen], poses=poses,
        velocity=np.repeat(velocity0[:, None], frames, axis=1), valid=np.ones((len(chosen), frames), bool),
        stopped=~moving | (speed <= C.STOPPED_TRACK_SPEED), ignored=np.asarray(collided, bool),
    )


def _idm_step(progress: np.ndarray, velocity: np.ndarray, lead: np.ndarray, target: np.ndarray) -> tuple:
    """BatchIDMPolicy.propagate: lead (B, 3) = progress, velocity, rear length."""
    s_star = (C.IDM_MIN_GAP + velocity * C.IDM_HEADWAY
              + velocity * (velocity - lead[:, 1]) / (2 * np.sqrt(C.IDM_ACCEL_MAX * C.IDM_DECEL_MAX)))
    s_alpha = np.maximum(lead[:, 0] - progress - lead[:, 2], C.IDM_MIN_GAP)
    accel = C.IDM_ACCEL_MAX * (1 - (velocity / target) ** C.IDM_EXPONENT - (s_star / s_alpha) ** 2)
    accel = np.clip(accel, -C.IDM_DECEL_MAX, C.IDM_ACCEL_MAX)
    return progress + C.DT * velocity, velocity + C.DT * accel


class Obstacles:
    """What PDM-Closed's IDM can follow: the forecast objects that are not ignored, then the red lights (static, in
    every frame). Speeds (ground speed along `heading`, 0 for static objects and red lights) and headings are the
    t0 ones; boxes and progress points (whose projection on a path is the obstacle's progress) are per frame."""

    def __init__(self, objects: Objects, red_lights: np.ndarray):
        keep = np.flatnonzero(~objects.ignored)
        velocity = objects.velocity[keep, 0]
        moving = np.where(objects.is_agent[keep], np.hypot(velocity[:, 0], velocity[:, 1]), 0.0)
        self.speed = np.concatenate([moving, np.zeros(len(red_lights))])
        self.heading = np.concatenate([objects.poses[keep, 0, 2], np.zeros(len(red_lights))])
        self._corners = objects.corners()[keep]  # (K, F, 4, 2)
        self._centres = objects.poses[keep, :, :2]  # (K, F, 2)
        self._red = red_lights
        self._red_points = shapely.get_coordinates(shapely.centroid(red_lights)).reshape(-1, 2)

    def at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(N,) polygons and (N, 2) progress points at `frame`."""
        boxes = shapely.polygons(self._corners[:, frame]) if len(self._corners) else np.zeros(0, object)
        points = np.concatenate([self._centres[:, frame], self._red_points])
        return np.concatenate([boxes, self._red]).astype(object), points


def _leading_agents(path: Path, corridor, obstacles: Obstacles, frame: int, progress: np.ndarray, poses: np.ndarray,
                    ego: EgoParams) -> np.ndarray:
    """(B, 3) lead progress, velocity, rear length for proposals at `progress` / `poses` (B, 3), the obstacles as
    at `frame`. Without a leader the gap is to the path's end."""
    b = len(progress)
    out = np.zeros((b, 3))
    out[:, 0] = path.length
    out[:, 2] = ego.length / 2
    polygons, points = obstacles.at(frame)
    candidates = np.flatnonzero(shapely.intersects(corridor, polygons))
    if len(candidates) == 0:
        return out
    obj_progress = path.project(points[candidates])
    ego_corners, _ = ego_footprint(poses, ego.length, ego.width, ego.rear_axle_to_center)
    ego_polygons = shapely.polygons(ego_corners)
    distances = shapely.distance(ego_polygons[:, None], polygons[candidates][None, :])  # (B, K)
    for i in range(b):
        ahead = np.flatnonzero(obj_progress > progress[i])
        if len(ahead) == 0:
            continue
        nearest = candidates[ahead[np.argmin(distances[i, ahead])]]
        along = np.cos(normalize_angle(obstacles.heading[nearest] - poses[i, 2]))
        out[i] = [progress[i] + distances[i, ahead].min(), obstacles.speed[nearest] * along, 0.0]
    return out


def red_light_obstacles(scene: ScoringScene) -> np.ndarray:
    """(R,) polygons of the scene's red lights, less those the ego's t0 footprint lies wholly inside."""
    if not scene.red_lights:
        return np.zeros(0, object)
    polygons = np.array([shapely.Polygon(np.asarray(r, np.float64)) for r in scene.red_lights], dtype=object)
    corners, _ = ego_footprint(scene.ego_state, scene.ego.length, scene.ego.width, scene.ego.rear_axle_to_center)
    return polygons[~shapely.within(shapely.Polygon(corners), polygons)]


def idm_proposals(scene: ScoringScene, paths: list[Path], speed_limit: float | None,
                  forecast: Objects) -> np.ndarray:
    """The 15 proposals' poses, (len(paths) * 5, 41, 3): path-major, speed fraction minor."""
    targets = np.array(C.PDM_SPEED_FRACTIONS) * (speed_limit if speed_limit is not None else C.PDM_FALLBACK_SPEED)
    obstacles = Obstacles(forecast, red_light_obstacles(scene))
    rear_axle = scene.ego_state[:2]
    out = []
    for path in paths:
        n = len(targets)
        progress = np.full(n, path.project(rear_axle[None])[0])
        velocity = np.full(n, scene.ego_state[C.VX])
        poses = np.empty((n, C.NUM_STATES, 3))
        poses[:, 0] = path.interpolate(progress)
        lead = np.zeros((n, 3))  # NAVSIM leaves step 0's leading-agent state unset
        end = progress[0] + abs(targets.max()) * C.PDM_TRAJECTORY_STEPS * C.DT
        ahead = shapely.ops.substring(path.line, np.clip(progress[0], 0, path.length), np.clip(end, 0, path.length))
        corridor = shapely.buffer(ahead, scene.ego.width / 2, cap_style="square")
        shapely.prepare(corridor)
        for k in range(1, C.NUM_STATES):
            if k % C.PDM_LEAD_UPDATE_STEPS == 0:
                lead = _leading_agents(path, corridor, obstacles, k, progress, poses[:, k - 1], scene.ego)
            progress, velocity = _idm_step(progress, velocity, lead, targets)
            poses[:, k] = path.interpolate(progress)
        out.append(poses)
    return np.concatenate(out, axis=0)


def pdm_closed_reference(scene: ScoringScene, speed_limit: float | None, filters: ComfortFilters) -> np.ndarray:
    """(41, 3) reference poses of the best-scoring proposal."""
    center = Path.from_points(scene.centerline)
    paths = [center] + [center.offset(d) for d in C.PDM_LATERAL_OFFSETS]
    forecast = forecast_objects(scene)
    proposals = idm_proposals(scene, paths, speed_limit, forecast)
    states = simulate(proposals, scene.ego_state, scene.ego.wheel_base)
    metrics = evaluate(replace(scene, objects=forecast), states, filters)
    _, pdms = batch_scores(metrics, C.PDM_CLOSED_PROGRESS_THRESHOLD_M)
    return proposals[int(np.argmax(pdms))]


def starting_lane_speed_limit(map_data: MapData, pose: np.ndarray, ego: EgoParams) -> float | None:
    """Speed limit of PDM's starting lane (§5.3): an on-route lane polygon holding the rear axle with the
    smallest heading error to its centreline, else one holding the ego centre, else the on-route lane polygon
    nearest the ego footprint. None where there is no such lane or it has no limit."""
    lanes = {lane.id: lane for lane in map_data.lanes}
    route = [p for p in map_data.polygons
             if p.type in LANE_POLYGON_TYPES and p.id in set(map_data.route_lane_ids) and p.id in lanes]
    if not route:
        return None
    polygons = np.array([shapely.Polygon(np.asarray(p.exterior, np.float64)) for p in route], dtype=object)
    pose = np.asarray(pose, np.float64)
    corners, center = ego_footprint(pose, ego.length, ego.width, ego.rear_axle_to_center)
    holding = np.flatnonzero(shapely.intersects(polygons, shapely.points(pose[:2])))
    if len(holding):
        errors = [abs(_heading_error(lanes[route[i].id].centerline, pose)) for i in holding]
        chosen = route[holding[int(np.argmin(errors))]]
    else:
        containing = np.flatnonzero(shapely.contains_xy(polygons, center[0], center[1]))
        if len(containing):
            chosen = route[containing[0]]
        else:
            chosen = route[int(np.argmin(shapely.distance(polygons, shapely.Polygon(corners))))]
    return lanes[chosen.id].speed_limit


def _heading_error(centerline: np.ndarray, pose: np.ndarray) -> float:
    line = np.asarray(centerline, np.float64)
    if len(line) < 2:
        return np.inf
    nearest = int(np.argmin(np.hypot(*(line - pose[:2]).T)))
    a, b = (nearest, nearest + 1) if nearest + 1 < len(line) else (nearest - 1, nearest)
    direction = np.arctan2(line[b, 1] - line[a, 1], line[b, 0] - line[a, 0])
    return float(normalize_angle(pose[2] - direction))
