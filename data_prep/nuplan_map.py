"""nuPlan maps (nuplan-maps-v1.0 GeoPackages) as the NAVSIM metric cache uses them.

Layout under a maps root (`NUPLAN_MAPS_ROOT`, by default `<data.root>/maps`): `nuplan-maps-v1.0.json` names each
location's version, and the map is `<location>/<version>/map.gpkg`. The vector layers read here and their
nuPlan semantic layer (nuplan-devkit `NuPlanMap._vector_layer_mapping`):

| GeoPackage layer                          | nuPlan layer        | columns read (besides fid and the geometry)    |
|-------------------------------------------|---------------------|------------------------------------------------|
| lane_groups_polygons                      | ROADBLOCK           |                                                |
| lane_group_connectors                     | ROADBLOCK_CONNECTOR |                                                |
| lanes_polygons                            | LANE                | lane_group_fid, lane_index, speed_limit_mps    |
| lane_connectors                           | LANE_CONNECTOR      | exit_lane_fid, entry_lane_fid,                 |
|                                           |                     | lane_group_connector_fid, speed_limit_mps      |
| gen_lane_connectors_scaled_width_polygons | (connector polygon) | lane_connector_fid                             |
| baseline_paths                            | BASELINE_PATHS      | lane_fid, lane_connector_fid                   |
| intersections                             | INTERSECTION        |                                                |
| carpark_areas                             | CARPARK_AREA        |                                                |

Topology as in nuplan-devkit: a lane's successors are the connectors whose `exit_lane_fid` is the lane; a
connector's successor is its `entry_lane_fid`; a roadblock's interior lanes are the lanes with its
`lane_group_fid`, a roadblock connector's are the connectors with its `lane_group_connector_fid`; within a
roadblock lanes are numbered left to right by `lane_index`. Geometries are stored in WGS84 and projected into
the UTM zone named by the `meta` table's `projectedCoordSystem`, the frame of the logs' poses.
"""

from __future__ import annotations

import functools
import json
import math
import re
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely

from data_prep.nuplan_gpkg import FeatureTable, connect, read_attribute, read_features, srs_epsg
from data_prep.nuplan_utm import lonlat_to_utm, utm_zone_of_epsg
from pipeline.errors import DataError

MAP_VERSION = "nuplan-maps-v1.0"
WGS84_EPSG = 4326
# NAVSIM's map names; OpenScene logs of Las Vegas may say "las_vegas" (navsim_scenario.py maps it).
LOCATION_ALIASES = {"las_vegas": "us-nv-las-vegas-strip"}

LAYERS = {
    "roadblocks": "lane_groups_polygons",
    "roadblock_connectors": "lane_group_connectors",
    "lanes": "lanes_polygons",
    "lane_connectors": "lane_connectors",
    "lane_connector_polygons": "gen_lane_connectors_scaled_width_polygons",
    "baselines": "baseline_paths",
    "intersections": "intersections",
    "carparks": "carpark_areas",
}


def map_file(maps_root: str | Path, location: str) -> Path:
    """`<maps_root>/<location>/<version>/map.gpkg`, the version read from nuplan-maps-v1.0.json."""
    version_file = Path(maps_root) / f"{MAP_VERSION}.json"
    location = LOCATION_ALIASES.get(location, location)
    try:
        versions = json.loads(version_file.read_text())
    except (OSError, ValueError) as e:
        raise DataError(version_file, MAP_VERSION, f"a readable nuPlan map version file ({e})",
                        reason="navsim: map version file") from None
    entry = versions.get(location) if isinstance(versions, dict) else None
    if not isinstance(entry, dict) or "version" not in entry:
        raise DataError(version_file, f"{location}.version", "a map version for the log's map_location",
                        reason="navsim: unknown map location")
    return Path(maps_root) / location / str(entry["version"]) / "map.gpkg"


def map_id(value) -> str | None:
    """nuPlan ids as strings ("123"), whether the layer stores them as integers, reals or text; None if null."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    text = str(value).strip()
    return text or None


def _speed(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


@dataclass
class MapLane:
    """A lane or lane connector, in UTM metres."""

    id: str
    roadblock: str  # lane_group_fid (lanes) or lane_group_connector_fid (connectors)
    connector: bool
    baseline: np.ndarray  # (P, 2) float64
    polygon: shapely.Geometry | None
    speed_limit: float | None
    successors: list[str] = field(default_factory=list)
    index: int | None = None  # lane_index, left to right (lanes only)
    left: str | None = None
    right: str | None = None

    @functools.cached_property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.baseline, axis=0), axis=1).sum())


@dataclass
class MapBlock:
    """A roadblock (lane group) or roadblock connector and its interior lanes / connectors."""

    id: str
    connector: bool
    polygon: shapely.Geometry
    interior: list[str] = field(default_factory=list)


class NuplanMap:
    """One location's map, loaded whole and indexed (STRtrees) for radius queries."""

    def __init__(self, path: Path, blocks: dict[str, MapBlock], lanes: dict[str, MapLane],
                 areas: dict[str, list[tuple[str, shapely.Geometry]]]):
        self.path, self.blocks, self.lanes, self.areas = path, blocks, lanes, areas
        self._block_ids = list(blocks)
        self._block_tree = shapely.STRtree([b.polygon for b in blocks.values()])
        self._area_trees = {k: shapely.STRtree([g for _, g in v]) for k, v in areas.items()}

    def block(self, block_id: str) -> MapBlock | None:
        return self.blocks.get(block_id)

    def drivable_polygons(self, center: np.ndarray, radius: float) -> list[tuple[str, str, shapely.Geometry]]:
        """(id, type, polygon) as NAVSIM's PDMDrivableMap.from_simulation builds it: map objects whose geometry
        intersects the square of half-size `radius` around `center` (nuPlan's get_proximal_map_objects); each
        roadblock's polygon and all its lanes; the lane connectors of each roadblock connector (not the
        connector's own polygon); intersections and car parks."""
        x, y = float(center[0]), float(center[1])
        patch = shapely.box(x - radius, y - radius, x + radius, y + radius)
        out: list[tuple[str, str, shapely.Geometry]] = []
        for i in sorted(self._block_tree.query(patch, predicate="intersects")):
            block = self.blocks[self._block_ids[i]]
            if not block.connector:
                out.append((block.id, "ROADBLOCK", block.polygon))
            kind = "LANE_CONNECTOR" if block.connector else "LANE"
            out += [(lid, kind, self.lanes[lid].polygon) for lid in block.interior
                    if self.lanes[lid].polygon is not None]
        for kind, layer in (("INTERSECTION", "intersections"), ("CARPARK_AREA", "carparks")):
            for i in sorted(self._area_trees[layer].query(patch, predicate="intersects")):
                out.append((self.areas[layer][i][0], kind, self.areas[layer][i][1]))
        return out


@functools.lru_cache(maxsize=4)
def load_map(path: str | Path) -> NuplanMap:
    """Read and project a map.gpkg (cached per process: a city map is read once, then shared by all its logs)."""
    path = Path(path)
    try:
        with connect(path) as conn:
            to_utm = _projection(conn, path)
            tables = {}
            for key, layer in LAYERS.items():
                tables[key] = read_features(conn, path, layer)
                tables[key].geometry = to_utm(tables[key].srs_id, tables[key].geometry)
    except sqlite3.DatabaseError as e:
        raise DataError(path, "map.gpkg", f"a readable GeoPackage ({e})", reason="navsim: corrupt map file") from None
    return _build(path, tables)


def _projection(conn: sqlite3.Connection, path: Path):
    value = read_attribute(conn, path, "meta", "projectedCoordSystem")
    match = re.fullmatch(r"\s*epsg:(\d+)\s*", value, flags=re.IGNORECASE)
    try:
        target = int(match.group(1)) if match else -1
        zone, south = utm_zone_of_epsg(target)
    except ValueError:
        raise DataError(path, "meta.projectedCoordSystem", f"'epsg:<a WGS84 UTM zone>', got '{value}'",
                        reason="navsim: bad map CRS") from None

    def to_utm(srs_id: int, geometry: np.ndarray) -> np.ndarray:
        source = srs_epsg(conn, srs_id, path) if srs_id > 0 else target
        if source == target:
            return geometry
        if source != WGS84_EPSG:
            raise DataError(path, f"gpkg_spatial_ref_sys[{srs_id}]", f"EPSG:{WGS84_EPSG} or EPSG:{target}",
                            reason="navsim: bad map CRS")
        return shapely.transform(geometry, lambda c: np.stack(lonlat_to_utm(c[:, 0], c[:, 1], zone, south), axis=1))

    return to_utm


def _polygon(table: FeatureTable, i: int, layer: str, path: Path) -> shapely.Geometry:
    geom = table.geometry[i]
    if geom is None or shapely.get_type_id(geom) not in (3, 6):  # Polygon, MultiPolygon
        raise DataError(path, f"{layer}[fid={table.columns['fid'][i]}]", "a polygon geometry",
                        reason="navsim: bad map geometry")
    return geom


def _require(table: FeatureTable, layer: str, path: Path, *names: str) -> None:
    missing = [n for n in ("fid", *names) if n not in table.columns]
    if missing:
        raise DataError(path, f"{layer}.{missing[0]}", "the column of the nuPlan map schema",
                        reason="navsim: map layer column missing")


def _build(path: Path, t: dict[str, FeatureTable]) -> NuplanMap:
    for key, cols in {
        "lanes": ("lane_group_fid", "lane_index", "speed_limit_mps"),
        "lane_connectors": ("exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps"),
        "lane_connector_polygons": ("lane_connector_fid",),
        "baselines": ("lane_fid", "lane_connector_fid"),
    }.items():
        _require(t[key], LAYERS[key], path, *cols)
    for key in ("roadblocks", "roadblock_connectors", "intersections", "carparks"):
        _require(t[key], LAYERS[key], path)

    baselines: dict[tuple[bool, str], np.ndarray] = {}
    b = t["baselines"]
    for i in range(len(b)):
        geom = b.geometry[i]
        if geom is None or shapely.get_type_id(geom) != 1:  # LineString
            raise DataError(path, f"baseline_paths[fid={b.columns['fid'][i]}]", "a line string",
                            reason="navsim: bad map geometry")
        coords = shapely.get_coordinates(geom)
        for connector, col in ((False, "lane_fid"), (True, "lane_connector_fid")):
            owner = map_id(b.columns[col][i])
            if owner is not None:
                baselines[(connector, owner)] = coords

    def baseline(connector: bool, lane_id: str, layer: str) -> np.ndarray:
        coords = baselines.get((connector, lane_id))
        if coords is None or len(coords) < 2:
            raise DataError(path, f"baseline_paths[{'lane_connector_fid' if connector else 'lane_fid'}={lane_id}]",
                            f"a baseline path of two or more points for {layer} {lane_id}",
                            reason="navsim: bad map geometry")
        return coords

    def unique(table: dict, key: str, layer: str) -> str:
        if key in table:
            raise DataError(path, f"{layer}[fid={key}]", "ids unique across lanes and lane connectors, and across "
                            "roadblocks and roadblock connectors", reason="navsim: duplicate map id")
        return key

    lanes: dict[str, MapLane] = {}
    lt = t["lanes"]
    for i in range(len(lt)):
        lid = unique(lanes, map_id(lt.columns["fid"][i]), LAYERS["lanes"])
        index = lt.columns["lane_index"][i]
        lanes[lid] = MapLane(
            id=lid, roadblock=map_id(lt.columns["lane_group_fid"][i]), connector=False,
            baseline=baseline(False, lid, "lane"), polygon=_polygon(lt, i, LAYERS["lanes"], path),
            speed_limit=_speed(lt.columns["speed_limit_mps"][i]),
            index=None if _speed(index) is None else int(float(index)),
        )
    lc_polygons = {map_id(v): t["lane_connector_polygons"].geometry[i]
                   for i, v in enumerate(t["lane_connector_polygons"].columns["lane_connector_fid"])}
    ct = t["lane_connectors"]
    for i in range(len(ct)):
        cid = unique(lanes, map_id(ct.columns["fid"][i]), LAYERS["lane_connectors"])
        polygon = lc_polygons.get(cid)
        lanes[cid] = MapLane(
            id=cid, roadblock=map_id(ct.columns["lane_group_connector_fid"][i]), connector=True,
            baseline=baseline(True, cid, "lane connector"),
            polygon=polygon if polygon is not None and shapely.get_type_id(polygon) in (3, 6) else None,
            speed_limit=_speed(ct.columns["speed_limit_mps"][i]),
        )
        exit_lane, entry_lane = map_id(ct.columns["exit_lane_fid"][i]), map_id(ct.columns["entry_lane_fid"][i])
        if entry_lane is not None:
            lanes[cid].successors.append(entry_lane)
        if exit_lane in lanes and not lanes[exit_lane].connector:
            lanes[exit_lane].successors.append(cid)

    blocks: dict[str, MapBlock] = {}
    for key, connector in (("roadblocks", False), ("roadblock_connectors", True)):
        bt = t[key]
        for i in range(len(bt)):
            bid = unique(blocks, map_id(bt.columns["fid"][i]), LAYERS[key])
            blocks[bid] = MapBlock(bid, connector, _polygon(bt, i, LAYERS[key], path))
    for lane in lanes.values():
        block = blocks.get(lane.roadblock)
        if block is not None and block.connector == lane.connector:
            block.interior.append(lane.id)
    for block in blocks.values():
        ranked = sorted((lanes[i].index, i) for i in block.interior if lanes[i].index is not None)
        for (left_index, left), (right_index, right) in zip(ranked, ranked[1:]):
            if right_index == left_index + 1:
                lanes[left].right, lanes[right].left = right, left

    areas = {key: [(map_id(t[key].columns["fid"][i]), _polygon(t[key], i, LAYERS[key], path))
                   for i in range(len(t[key]))] for key in ("intersections", "carparks")}
    return NuplanMap(path, blocks, lanes, areas)
