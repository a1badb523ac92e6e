"""Route lanes and the route centreline, as NAVSIM's metric cache gets them from PDM-Closed.

`route_lane_ids` are the interior lanes / lane connectors of the log's route roadblocks (the current frame's
`roadblock_ids`, de-duplicated in order). The centreline follows PDM-Closed (`abstract_pdm_planner.py`):
starting lane = the on-route lane under the rear axle with the smallest heading error (else an on-route lane
containing the ego centre, else the nearest one); Dijkstra over successor edges restricted to on-route lanes,
cost = baseline length, goal = a lane in the last roadblock of a 30-roadblock window from the starting one,
falling back to the shortest of the deepest paths when the goal is unreachable; the lanes' baselines are
concatenated.

Not reproduced: PDM-Closed's `route_roadblock_correction` (the BFS repairs for an ego starting off-route, gaps
between consecutive route roadblocks, and loops). Where a log's route needs those repairs, our centreline can
end early or start from the nearest on-route lane instead of the repaired one.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
import shapely

from data_prep.geometry import wrap_angle
from data_prep.nuplan_map import NuplanMap
from data_prep.route import INTERSECTION_LOOKAHEAD_M, TURN_THRESHOLD_RAD

SEARCH_DEPTH = 30


@dataclass
class Route:
    lane_ids: list[str]  # their interior lanes and lane connectors (NAVSIM's route_lane_ids)
    path: list[str]  # the lanes the centreline runs through
    centerline: np.ndarray  # (R, 2) float64, map frame


def _point_headings(line: np.ndarray) -> np.ndarray:
    """nuPlan's discrete-path headings: each point faces the next; the last repeats the one before."""
    d = np.diff(line, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.append(h, h[-1])


def starting_lane(nmap: NuplanMap, lane_ids: list[str], rear_axle: np.ndarray,
                  footprint: shapely.Geometry) -> str | None:
    """rear_axle (3,) x, y, heading; footprint = the ego's box polygon (its centroid is the ego centre)."""
    point = shapely.Point(rear_axle[0], rear_axle[1])
    lanes = [nmap.lanes[i] for i in lane_ids if nmap.lanes[i].polygon is not None]
    under = [lane for lane in lanes if lane.polygon.intersects(point)]
    if under:
        errors = []
        for lane in under:
            nearest = np.argmin(np.linalg.norm(lane.baseline - rear_axle[:2], axis=1))
            errors.append(abs(wrap_angle(_point_headings(lane.baseline)[nearest] - rear_axle[2])))
        return under[int(np.argmin(errors))].id
    center = footprint.centroid
    best, best_distance = None, np.inf
    for lane in lanes:
        if lane.polygon.contains(center):
            return lane.id
        distance = lane.polygon.distance(footprint)
        if distance < best_distance:
            best, best_distance = lane.id, distance
    return best


def shortest_lane_path(nmap: NuplanMap, start: str, candidates: set[str], target_block: str) -> tuple[list[str], bool]:
    """Dijkstra from `start` along successors inside `candidates` to any lane of `target_block`.
    Returns (lane path, found); when not found, the cheapest of the deepest expanded paths."""
    dist, depth, parent = {start: 1.0}, {start: 1}, {start: None}  # PDM-Closed starts at distance 1
    heap, pushes, expanded, done = [(1.0, 0, start)], 1, [], set()
    end, found = start, False
    while heap:
        d, _, lane = heapq.heappop(heap)
        if lane in done:
            continue
        if nmap.lanes[lane].roadblock == target_block:
            end, found = lane, True
            break
        expanded.append(lane)
        done.add(lane)
        for nxt in nmap.lanes[lane].successors:
            if nxt not in candidates or nxt in done or nxt not in nmap.lanes:
                continue
            alt = d + nmap.lanes[nxt].length
            if alt < dist.get(nxt, np.inf):
                dist[nxt], depth[nxt], parent[nxt] = alt, depth[lane] + 1, lane
                heapq.heappush(heap, (alt, pushes, nxt))
                pushes += 1
    if not found:
        deepest = max(depth[lane] for lane in expanded)
        end = min((dist[lane], i, lane) for i, lane in enumerate(expanded) if depth[lane] == deepest)[2]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1], found


def plan_route(nmap: NuplanMap, roadblock_ids: list[str], rear_axle: np.ndarray, footprint: shapely.Geometry) -> Route:
    """The route of one frame. `roadblock_ids` must be non-empty and found in the map (checked by the caller)."""
    blocks = [nmap.blocks[b] for b in dict.fromkeys(roadblock_ids) if b in nmap.blocks]
    lane_ids = [lane for block in blocks for lane in block.interior]
    block_ids = [b.id for b in blocks]
    start = starting_lane(nmap, lane_ids, rear_axle, footprint)
    if start is None:
        return Route(lane_ids, [], np.zeros((0, 2)))
    start_block = nmap.lanes[start].roadblock
    first = block_ids.index(start_block) if start_block in block_ids else 0
    target = block_ids[first:first + SEARCH_DEPTH][-1]
    path, _ = shortest_lane_path(nmap, start, set(lane_ids), target)
    line = np.concatenate([nmap.lanes[lane].baseline for lane in path])
    keep = np.ones(len(line), bool)
    keep[1:] = np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-6
    return Route(lane_ids, path, line[keep])


def _end_headings(line: np.ndarray) -> tuple[float, float]:
    d0, d1 = line[1] - line[0], line[-1] - line[-2]
    return float(np.arctan2(d0[1], d0[0])), float(np.arctan2(d1[1], d1[0]))


def intersection_turn(nmap: NuplanMap, route: Route, position: np.ndarray) -> str | None:
    """Which way the route leaves the first run of lane connectors (nuPlan's intersection lanes) that the
    ego at `position` is in or reaches within INTERSECTION_LOOKAHEAD_M: "left", "right", "straight" or None.
    The same facts data_prep.route gives the other sources' instructions."""
    if not route.path:
        return None
    lengths = np.array([nmap.lanes[lane].length for lane in route.path])
    ends = np.cumsum(lengths)
    here = shapely.LineString(route.centerline).project(shapely.Point(position[0], position[1]))
    run = []
    for lane, s0, s1 in zip(route.path, ends - lengths, ends):
        if nmap.lanes[lane].connector and s1 > here and (run or s0 <= here + INTERSECTION_LOOKAHEAD_M):
            run.append(lane)
        elif run:
            break
    if not run:
        return None
    entry, _ = _end_headings(nmap.lanes[run[0]].baseline)
    _, leave = _end_headings(nmap.lanes[run[-1]].baseline)
    turn = float(wrap_angle(leave - entry))
    if turn >= TURN_THRESHOLD_RAD:
        return "left"
    if turn <= -TURN_THRESHOLD_RAD:
        return "right"
    return "straight"
