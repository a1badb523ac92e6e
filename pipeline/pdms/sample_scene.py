"""A Sample (ego frame at t0) as a ScoringScene, and how NAVSIM fields a source lacks are filled.

- Ego: the initial state is ego_history[-1] (rear axle; velocity and acceleration rotated into the body
  frame), steering angle, steering rate, yaw rate and yaw acceleration 0, as NAVSIM builds it; the
  vehicle is sample.ego_params (NAVSIM always scores with the Pacifica, the EgoParams default).
- Objects: Sample.agents at 10 Hz, 51 frames (t0 ... t0 + 5 s; frames a source could not observe are
  invalid, which means absent, as a track that has left NAVSIM's log). Each source maps its own classes to
  NAVSIM's (AGENT_TYPES) when it builds the Sample; the scorer uses the class for two things only: VEHICLE /
  PEDESTRIAN / BICYCLE are agents (an at-fault collision gives NC 0) and the rest static (0.5, and always
  "stopped"). NAVSIM's stopped flag is not stored: it is derived here, as NAVSIM derives it, from each
  track's first valid frame, with size and class: a static class or a first-frame speed <= 0.05 m/s. So a
  car that is parked when first seen stays a stopped track even after it drives off.
- Map: the Sample's polygons within 100 m of the ego centre (NAVSIM's map radius; a polygon counts if any
  part of it is that close). Only ROADBLOCK, INTERSECTION and CARPARK_AREA polygons are drivable; LANE /
  LANE_CONNECTOR polygons decide "multiple lanes" and, with map.route_lane_ids, "oncoming traffic". A
  source whose map has lanes but no roadblocks must add the roadblock polygons itself (a road segment's
  lanes merged), otherwise every corner is off the drivable area.
- Route: map.route is the centreline ego progress is measured along and PDM-Closed follows; the starting
  lane's speed_limit sets PDM-Closed's target speeds (15 m/s where the lane has none).
- Traffic lights: the polygons of map.red_lights that are on the route (ids in map.route_lane_ids), as NAVSIM
  takes the red lane connectors of its route lanes: PDM-Closed's stop lines. A red light whose lane is not in
  the Sample's map is not there to stop at.
- Time: t0 is taken as 0 us (a Sample keeps no absolute time stamp), so NAVSIM's microsecond truncation of
  the sample times has no effect.
"""

from __future__ import annotations

import numpy as np
import shapely

from pipeline.errors import DataError
from pipeline.pdms import constants as C
from pipeline.pdms.areas import MapAreas
from pipeline.pdms.geometry import ego_footprint
from pipeline.pdms.observation import Objects
from pipeline.pdms.scoring_scene import ScoringScene
from pipeline.scene import LANE_POLYGON_TYPES, Sample


def sample_name(sample: Sample) -> str:
    try:
        return sample.key
    except KeyError:
        return "sample"


def initial_state(sample: Sample) -> np.ndarray:
    """ego_history[-1] as PDM's 11-state, velocity and acceleration in the body frame."""
    x, y, h, vx, vy, ax, ay = np.asarray(sample.ego_history[-1], np.float64)
    c, s = np.cos(h), np.sin(h)
    state = np.zeros(C.STATE_SIZE)
    state[[C.X, C.Y, C.HEADING]] = x, y, h
    state[[C.VX, C.VY]] = c * vx + s * vy, -s * vx + c * vy
    state[[C.AX, C.AY]] = c * ax + s * ay, -s * ax + c * ay
    return state


def sample_objects(sample: Sample) -> Objects:
    agents = sample.agents
    a, frames = agents.valid.shape
    states = np.zeros((a, max(frames, C.OBSERVATION_FRAMES), 5))
    valid = np.zeros((a, states.shape[1]), bool)
    states[:, :frames] = agents.states
    valid[:, :frames] = agents.valid
    size = np.asarray(agents.size, np.float64).reshape(a, 3)
    return Objects.from_tracks(list(agents.tokens), np.asarray(agents.types), size[:, 0], size[:, 1], states, valid)


def sample_map_areas(sample: Sample, center: np.ndarray) -> MapAreas:
    polygons = sample.map.polygons
    if not polygons:
        return MapAreas([], [], [], sample.map.route_lane_ids)
    for p in polygons:
        ring = np.asarray(p.exterior)
        if ring.ndim != 2 or ring.shape[1] != 2 or len(ring) < 3 or not np.all(np.isfinite(ring)):
            raise DataError(sample_name(sample), f"map.polygons[{p.id}].exterior", "(P >= 3, 2) finite points")
    shapes = np.array([shapely.Polygon(np.asarray(p.exterior, np.float64)) for p in polygons], dtype=object)
    near = shapely.dwithin(shapes, shapely.points(center), C.MAP_RADIUS_M)
    kept = [p for p, k in zip(polygons, near) if k]
    return MapAreas([p.id for p in kept], [p.type for p in kept], [np.asarray(p.exterior, np.float64) for p in kept],
                    sample.map.route_lane_ids)


def scene_from_sample(sample: Sample) -> ScoringScene:
    route = np.asarray(sample.map.route, np.float64)
    if route.ndim != 2 or route.shape[-1] != 2 or len(route) < 2 or not np.all(np.isfinite(route)):
        raise DataError(sample_name(sample), "map.route", "a route centreline of at least 2 finite points",
                        reason="no_route")
    state = initial_state(sample)
    ego = sample.ego_params
    _, center = ego_footprint(state, ego.length, ego.width, ego.rear_axle_to_center)
    return ScoringScene(ego_state=state, ego=ego, objects=sample_objects(sample),
                        areas=sample_map_areas(sample, center), centerline=route, red_lights=red_light_rings(sample))


def red_light_rings(sample: Sample) -> list[np.ndarray]:
    red = set(sample.map.red_lights) & set(sample.map.route_lane_ids)
    return [np.asarray(p.exterior, np.float64) for p in sample.map.polygons
            if p.id in red and p.type in LANE_POLYGON_TYPES]
