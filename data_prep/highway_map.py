"""A highway-env road network -> MapData in the project's global frame.

Frame: highway-env draws its world with y pointing down the screen, so read as a right-handed frame its roads are
mirror images (its lane 0 is the leftmost lane, its "right turn" lane turns left). The project's frames are
right-handed with y to the left; every highway-env position, heading and velocity is mirrored on the way in:
(x, y, heading) -> (x, -y, -heading). After that, traffic keeps right and circulates roundabouts counter-clockwise.

Mapping to NAVSIM's (nuPlan's) map layers:
- a highway-env lane (graph edge `from -> to`, index i) is cut into pieces of at most `max_lane_length_m` along s
  (highway-v0 is one 10 km edge; nuPlan lanes are tens of metres, and a sample keeps whole lanes near the ego).
  Each piece is a Lane `from>to#i` (`from>to#i:k` when cut) with its centreline, a lane polygon from
  lane.position(s, +-width/2), the lane's speed limit, successors by highway-env's own next-lane rule (same index
  where the next edge has as many lanes, else the next edge's closest lane), and left/right neighbours among the
  same piece of the edge's other lanes, ordered by their lateral offset;
- the lanes of an ordinary edge are parallel lanes of one road: type LANE, and the union of one piece of all of
  them is a ROADBLOCK;
- junction edges carry LANE_CONNECTORs and no roadblock: nuPlan adds no polygon of a roadblock connector to the
  drivable area, a junction is drivable through its INTERSECTION polygon (here the union of its connectors).
  Junction edges: intersection-* (the 4-way crossing) every `ir* -> il*` edge (right turn, straight, left turn),
  one junction; roundabout-* the entry edges that merge into the ring (`*es -> ring node`) and the exit edges that
  leave it (`ring node -> *xs`), one junction per ring node. highway-env leaves a ~5 m gap between these lanes and
  the ring lanes they lead to (from); the connectors are bridged across it (_bridge_roundabout_junctions) and their
  junction widened by the flare vehicles drive over (_merge_flare). The ring arcs are roads with two parallel lanes
  (LANE + ROADBLOCK), as nuPlan maps a multi-lane ring. Other environments have no junctions.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import shapely

from data_prep.builder import map_polygons
from pipeline.scene import Lane, MapData, MapPolygon

MIRROR = np.array([1.0, -1.0])
_ROUNDABOUT_RING = frozenset({"se", "ex", "ee", "nx", "ne", "wx", "we", "sx"})


def env_family(env_id: str) -> str:
    """'intersection-v0' -> 'intersection'."""
    return env_id.rsplit("-v", 1)[0]


def junction_of(env_id: str, edge: tuple[str, str]) -> str | None:
    """The junction an edge belongs to (its INTERSECTION id), or None for an ordinary road edge."""
    family, (start, end) = env_family(env_id), edge
    if family == "intersection" and start.startswith("ir") and end.startswith("il"):
        return "junction"
    if family == "roundabout":
        if end in _ROUNDABOUT_RING and start not in _ROUNDABOUT_RING:
            return f"junction_{end}"
        if start in _ROUNDABOUT_RING and end not in _ROUNDABOUT_RING:
            return f"junction_{start}"
    return None


@dataclass
class _Piece:
    """A stretch [s0, s1] of one highway-env lane, sampled in the project frame."""

    id: str
    edge: tuple[str, str]
    index: int  # lane index within the edge
    piece: int  # piece index along the lane
    centre: np.ndarray  # (K, 2)
    left: np.ndarray  # (K, 2) boundary on the left of the driving direction
    right: np.ndarray  # (K, 2)
    successors: list[str]
    speed_limit: float | None

    @property
    def polygon(self) -> np.ndarray:
        return np.concatenate([self.left, self.right[::-1]])


def road_map(network, env_id: str, step_m: float = 2.0, max_lane_length_m: float = 50.0, window=None) -> MapData:
    """MapData (global project frame) of a highway-env RoadNetwork. `window` (a shapely polygon in the project
    frame), if given, keeps only the lane pieces whose centreline passes through it."""
    counts = {  # pieces per edge: all lanes of an edge are cut alike, so neighbours pair up piece by piece
        (start, end): max(1, int(np.ceil(max(float(r.length) for r in raws) / max_lane_length_m)))
        for start, ends in network.graph.items()
        for end, raws in ends.items()
    }
    pieces: dict[str, _Piece] = {}
    for start, ends in network.graph.items():
        for end, raws in ends.items():
            for i, raw in enumerate(raws):
                for piece in _cut_lane(network, raw, (start, end), i, counts, step_m, window):
                    pieces[piece.id] = piece

    joins = _bridge_roundabout_junctions(pieces) if env_family(env_id) == "roundabout" else {}

    by_block: dict[tuple, list[_Piece]] = defaultdict(list)
    for p in pieces.values():
        by_block[(p.edge, p.piece)].append(p)
    neighbours: dict[str, tuple[str | None, str | None]] = {}
    for members in by_block.values():
        ordered = sorted(members, key=lambda m: _lateral_offset(m, members[0]))  # right to left
        for k, m in enumerate(ordered):
            neighbours[m.id] = (ordered[k + 1].id if k + 1 < len(ordered) else None, ordered[k - 1].id if k else None)
    lanes = [
        Lane(id=p.id, centerline=p.centre.astype(np.float32), successors=[s for s in p.successors if s in pieces],
             left=neighbours[p.id][0], right=neighbours[p.id][1], speed_limit=p.speed_limit)
        for p in pieces.values()
    ]

    shapes = {p.id: shapely.make_valid(shapely.Polygon(p.polygon)) for p in pieces.values()}
    polygons: list[MapPolygon] = []
    junction_parts: dict[str, list] = defaultdict(list)
    for p in pieces.values():
        junction = junction_of(env_id, p.edge)
        polygons.append(MapPolygon(p.id, "LANE_CONNECTOR" if junction else "LANE", p.polygon.astype(np.float32)))
        if junction:
            junction_parts[junction].append(shapes[p.id])
            if p.id in joins:
                junction_parts[junction].append(_merge_flare(shapes[p.id], *joins[p.id], shapes))
    for (edge, piece), members in by_block.items():
        if junction_of(env_id, edge) is None:
            block_id = f"{edge[0]}>{edge[1]}" + (f":{piece}" if ":" in members[0].id else "")
            polygons += map_polygons(shapely.union_all([shapes[m.id] for m in members]), block_id, "ROADBLOCK")
    for junction, parts in junction_parts.items():
        polygons += map_polygons(shapely.union_all(parts), junction, "INTERSECTION")
    return MapData(polygons=polygons, lanes=lanes, route=np.zeros((0, 2), np.float32), route_lane_ids=[])


def _piece_id(edge: tuple[str, str], index: int, piece: int, count: int) -> str:
    base = f"{edge[0]}>{edge[1]}#{index}"
    return base if count == 1 else f"{base}:{piece}"


def _cut_lane(network, raw, edge: tuple[str, str], index: int, counts: dict, step_m: float, window) -> list[_Piece]:
    count = counts[edge]
    bounds = np.linspace(0.0, float(raw.length), count + 1)
    last_successors = [_piece_id(nxt, k, 0, counts[nxt]) for nxt, k in _next_lanes(network, raw, edge, index)]
    limit = getattr(raw, "speed_limit", None)
    out = []
    for k in range(count):
        s = np.linspace(bounds[k], bounds[k + 1], max(2, int(np.ceil((bounds[k + 1] - bounds[k]) / step_m)) + 1))
        if window is not None:  # a curve strays at most half its length from its chord: a cheap test first
            chord = shapely.LineString([raw.position(s[0], 0.0) * MIRROR, raw.position(s[-1], 0.0) * MIRROR])
            if shapely.distance(chord, window) > s[-1] - s[0]:
                continue
        centre = np.array([raw.position(v, 0.0) for v in s]) * MIRROR
        if window is not None and not shapely.intersects(shapely.LineString(centre), window):
            continue
        half = np.array([raw.width_at(v) / 2.0 for v in s])
        plus = np.array([raw.position(v, w) for v, w in zip(s, half)]) * MIRROR
        minus = np.array([raw.position(v, -w) for v, w in zip(s, half)]) * MIRROR
        left, right = (plus, minus) if _is_left(centre, plus) else (minus, plus)
        successors = last_successors if k == count - 1 else [_piece_id(edge, index, k + 1, count)]
        out.append(_Piece(_piece_id(edge, index, k, count), edge, index, k, centre, left, right, successors,
                          None if limit is None else float(limit)))
    return out


def _is_left(centre: np.ndarray, boundary: np.ndarray) -> bool:
    mid = len(centre) // 2
    tangent = centre[min(mid + 1, len(centre) - 1)] - centre[max(mid - 1, 0)]
    offset = boundary[mid] - centre[mid]
    return bool(tangent[0] * offset[1] - tangent[1] * offset[0] > 0)


def _next_lanes(network, raw, edge: tuple[str, str], index: int) -> list[tuple[tuple[str, str], int]]:
    """highway-env's next-lane rule for each road leaving the lane's end node: (next edge, lane index)."""
    start, end = edge
    end_point = raw.position(raw.length, 0.0)
    out = []
    for nxt, raws in network.graph.get(end, {}).items():
        if len(raws) == len(network.graph[start][end]):
            k = index
        else:
            k = int(np.argmin([r.distance(end_point) for r in raws]))
        out.append(((end, nxt), k))
    return out


def _lateral_offset(of: _Piece, reference: _Piece) -> float:
    """Signed distance (left positive) of a piece's middle from the reference piece's centreline."""
    mid = len(reference.centre) // 2
    a, b = reference.centre[max(mid - 1, 0)], reference.centre[min(mid + 1, len(reference.centre) - 1)]
    t = (b - a) / max(np.linalg.norm(b - a), 1e-9)
    d = of.centre[len(of.centre) // 2] - reference.centre[mid]
    return float(t[0] * d[1] - t[1] * d[0])


def _bridge_roundabout_junctions(pieces: dict[str, _Piece]) -> dict[str, tuple[np.ndarray, str]]:
    """Close the gap highway-env leaves where a roundabout entry (exit) meets the ring.

    An entry lane ends ~5 m short of the start of the ring lane it leads to, inside the ring's previous arc, and an
    exit lane starts ~5 m past the end of the ring lane it leaves; vehicles steer across. Each entry is extended
    (each exit prepended) by a cubic Hermite curve to (from) that ring lane, tangents matched, so the lane graph
    is continuous in space as it is in highway-env's topology. Returns, per connector, the original join point
    and the ring lane's id, for _merge_flare.
    """
    joins = {}
    for p in pieces.values():
        if junction_of("roundabout", p.edge) is None:
            continue
        if p.edge[1] in _ROUNDABOUT_RING:  # entry: bridge to its successor
            ring = [pieces[s] for s in p.successors if s in pieces]
            if not ring:
                continue
            r = min(ring, key=lambda q: np.linalg.norm(q.centre[0] - p.centre[-1]))
            joins[p.id] = (p.centre[-1].copy(), r.id)
            bridge = _hermite(p.centre[-2:], r.centre[:2])
            left, right = _offsets(bridge, np.linalg.norm(p.left[-1] - p.right[-1]) / 2.0)
            p.centre = np.concatenate([p.centre, bridge[1:]])
            p.left, p.right = np.concatenate([p.left, left[1:]]), np.concatenate([p.right, right[1:]])
        else:  # exit: bridge from the ring lane that leads into it
            ring = [q for q in pieces.values() if p.id in q.successors and junction_of("roundabout", q.edge) is None]
            if not ring:
                continue
            r = min(ring, key=lambda q: np.linalg.norm(q.centre[-1] - p.centre[0]))
            joins[p.id] = (p.centre[0].copy(), r.id)
            bridge = _hermite(r.centre[-2:], p.centre[:2])
            left, right = _offsets(bridge, np.linalg.norm(p.left[0] - p.right[0]) / 2.0)
            p.centre = np.concatenate([bridge[:-1], p.centre])
            p.left, p.right = np.concatenate([left[:-1], p.left]), np.concatenate([right[:-1], p.right])
    return joins


def _hermite(before: np.ndarray, after: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    """Cubic Hermite curve from the end of `before` (its last two points give the tangent) to the start of
    `after` (first two points), sampled about every step_m; includes both end points."""
    p0, p1 = before[-1], after[0]
    chord = float(np.linalg.norm(p1 - p0))
    t0 = (before[-1] - before[-2]) / max(np.linalg.norm(before[-1] - before[-2]), 1e-9) * chord
    t1 = (after[1] - after[0]) / max(np.linalg.norm(after[1] - after[0]), 1e-9) * chord
    u = np.linspace(0.0, 1.0, max(2, int(np.ceil(chord / step_m)) + 1))[:, None]
    return ((2 * u**3 - 3 * u**2 + 1) * p0 + (u**3 - 2 * u**2 + u) * t0 + (-2 * u**3 + 3 * u**2) * p1
            + (u**3 - u**2) * t1)


def _offsets(line: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right offsets of a polyline by `half` along its normals."""
    tangent = np.gradient(line, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return line + half * normal, line - half * normal


def _merge_flare(connector, join: np.ndarray, ring_id: str, shapes: dict, radius_m: float = 6.0):
    """The road surface where a roundabout entry (exit) meets the ring: the convex hull, within radius_m of where
    highway-env's entry lane ends (exit lane starts), of the connector and the ring lane it joins. The ring lane's
    outer edge is convex, so the hull adds the flare vehicles cut across and nothing outside the ring."""
    both = shapely.union(connector, shapes[ring_id])
    return shapely.convex_hull(shapely.intersection(both, shapely.Point(join).buffer(radius_m)))
