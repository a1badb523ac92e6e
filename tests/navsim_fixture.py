"""Writes a tiny NAVSIM workspace in the real on-disk layout, for the navsim source's tests.

    <root>/maps/nuplan-maps-v1.0.json
    <root>/maps/us-nv-las-vegas-strip/9.15.1915/map.gpkg      GeoPackage: WGS84 geometries, `meta` names EPSG:32611
    <root>/navsim_logs/mini/<log>.pkl                        OpenScene frame dicts (every real key), 20 frames at 2 Hz
    <root>/sensor_blobs/mini/<log>/CAM_*/<token>.jpg          small solid-colour JPEGs, all 8 cameras

The scene, in a road frame (s along the road, d to its left) placed at ORIGIN in UTM zone 11 with heading THETA:
roadblock 100 (s -60..40, lanes 1011 left / 1012 right) -> roadblock connector 200 (connectors 2001, 2002 through
intersection 400) -> roadblock 101 (s 60..200, lanes 1021 / 1022); connector 2003 (in roadblock connector 201)
turns right from 1012 into the side road 102 (lane 1031); roadblock 103 lies 500 m ahead; car park 500 beside
the road. The ego drives lane 1012 at 10 m/s (s = -50 + 5 k); vehicle "veh1" drives lane 1011 at 4 m/s
(s = -40 + 2 k); pedestrian "ped1" walks at 1.5 m/s at d = 6 (s = -20 + 0.75 k), seen in frames 8-12 only;
cone "cone1" at (10, -4) is seen in frame 10 only. Frame 5 has no route; frame 4's command is "left".
"""

from __future__ import annotations

import json
import pickle
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from PIL import Image

from data_prep.nuplan_utm import utm_to_lonlat

ZONE = 11
ORIGIN = np.array([664000.0, 3998000.0])
THETA = 0.3
LOCATION = "us-nv-las-vegas-strip"
MAP_VERSION_DIR = "9.15.1915"
SPLIT = "mini"
LOG_NAME = "2021.05.12.22.00.38_veh-35_01008_01518"
N_FRAMES = 20
T_START_US = 1_620_856_838_000_000
EGO_SPEED = 10.0
EGO_PITCH, EGO_ROLL = 0.02, -0.015
ROUTE = ["100", "100", "200", "101"]
ALL_CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
IMAGE_SIZE = (48, 27)
LANE_SPEED = 13.4


def to_utm(s, d) -> np.ndarray:
    """Road-frame (s, d) -> UTM (x, y)."""
    c, n = np.cos(THETA), np.sin(THETA)
    s, d = np.asarray(s, float), np.asarray(d, float)
    return np.stack([ORIGIN[0] + c * s - n * d, ORIGIN[1] + n * s + c * d], axis=-1)


def ego_s(k: int) -> float:
    return -50.0 + EGO_SPEED * 0.5 * k


EGO_D = -1.75


def camera_colour(camera: str, frame: int) -> tuple[int, int, int]:
    return 20 + 25 * ALL_CAMERAS.index(camera), 10 + 12 * frame, 200


def _rect(s0, s1, d0, d1) -> shapely.Polygon:
    return shapely.Polygon(to_utm([s0, s1, s1, s0], [d0, d0, d1, d1]))


def _line(s, d) -> shapely.LineString:
    return shapely.LineString(to_utm(s, d))


# ------------------------------------------------------------------------------------------------ the map

def map_layers() -> dict[str, tuple[str, list[tuple[str, str]], list[dict]]]:
    """layer -> (geometry type, attribute columns, rows with 'fid', 'geom' (UTM shapely) and attributes)."""
    s_rb0, s_rb1 = np.arange(-60, 41, 10.0), np.arange(60, 201, 10.0)
    lane_cols = [("lane_fid", "INTEGER"), ("lane_group_fid", "INTEGER"), ("lane_index", "INTEGER"),
                 ("speed_limit_mps", "REAL"), ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER")]

    def lane(fid, group, index, s0, s1, d0, d1):
        return dict(fid=fid, geom=_rect(s0, s1, d0, d1), lane_fid=fid, lane_group_fid=group, lane_index=index,
                    speed_limit_mps=LANE_SPEED, left_boundary_fid=None, right_boundary_fid=None)

    arc = np.radians(np.linspace(0.0, 90.0, 10))  # quarter circle of radius 23.5 m: heading 0 -> -90 deg
    turn = _line(40.0 + 23.5 * np.sin(arc), -25.25 + 23.5 * np.cos(arc))
    connectors = {  # fid: (exit lane, entry lane, roadblock connector, baseline, polygon, speed)
        2001: (1011, 1021, 200, _line([40, 60], [1.75, 1.75]), _rect(40, 60, 0, 3.5), LANE_SPEED),
        2002: (1012, 1022, 200, _line([40, 60], [-1.75, -1.75]), _rect(40, 60, -3.5, 0), LANE_SPEED),
        2003: (1012, 1031, 201, turn, shapely.buffer(turn, 1.75, cap_style="flat"), None),
    }
    baselines = [
        (1011, None, _line(s_rb0, np.full_like(s_rb0, 1.75))), (1012, None, _line(s_rb0, np.full_like(s_rb0, -1.75))),
        (1021, None, _line(s_rb1, np.full_like(s_rb1, 1.75))), (1022, None, _line(s_rb1, np.full_like(s_rb1, -1.75))),
        (1031, None, _line([63.5, 63.5], [-25.25, -100])), (1041, None, _line([500, 600], [0, 0])),
    ] + [(None, fid, c[3]) for fid, c in connectors.items()]
    return {
        "lane_groups_polygons": ("POLYGON", [("intersection_fid", "INTEGER")], [
            dict(fid=100, geom=_rect(-60, 40, -3.5, 3.5), intersection_fid=None),
            dict(fid=101, geom=_rect(60, 200, -3.5, 3.5), intersection_fid=None),
            dict(fid=102, geom=_rect(60, 67, -100, -25.25), intersection_fid=None),
            dict(fid=103, geom=_rect(500, 600, -1.75, 1.75), intersection_fid=None),
        ]),
        "lane_group_connectors": ("POLYGON", [("from_lane_group_fid", "INTEGER"), ("to_lane_group_fid", "INTEGER")], [
            dict(fid=200, geom=_rect(40, 60, -3.5, 3.5), from_lane_group_fid=100, to_lane_group_fid=101),
            dict(fid=201, geom=shapely.buffer(turn, 2.0, cap_style="flat"), from_lane_group_fid=100,
                 to_lane_group_fid=102),
        ]),
        "lanes_polygons": ("POLYGON", lane_cols, [
            lane(1011, 100, 0, -60, 40, 0, 3.5), lane(1012, 100, 1, -60, 40, -3.5, 0),
            lane(1021, 101, 0, 60, 200, 0, 3.5), lane(1022, 101, 1, 60, 200, -3.5, 0),
            lane(1031, 102, 0, 60, 67, -100, -25.25), lane(1041, 103, 0, 500, 600, -1.75, 1.75),
        ]),
        "lane_connectors": ("LINESTRING", [("exit_lane_fid", "INTEGER"), ("entry_lane_fid", "INTEGER"),
                                           ("lane_group_connector_fid", "INTEGER"), ("speed_limit_mps", "REAL"),
                                           ("traffic_light_stop_line_fids", "TEXT")], [
            dict(fid=fid, geom=c[3], exit_lane_fid=c[0], entry_lane_fid=c[1], lane_group_connector_fid=c[2],
                 speed_limit_mps=c[5], traffic_light_stop_line_fids="") for fid, c in connectors.items()
        ]),
        "gen_lane_connectors_scaled_width_polygons": ("POLYGON", [
            ("lane_connector_fid", "INTEGER"), ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER")], [
            dict(fid=i + 1, geom=c[4], lane_connector_fid=fid, left_boundary_fid=None, right_boundary_fid=None)
            for i, (fid, c) in enumerate(connectors.items())
        ]),
        "baseline_paths": ("LINESTRING", [("lane_fid", "INTEGER"), ("lane_connector_fid", "INTEGER")], [
            dict(fid=i + 1, geom=g, lane_fid=lf, lane_connector_fid=cf) for i, (lf, cf, g) in enumerate(baselines)
        ]),
        "intersections": ("POLYGON", [("intersection_type_fid", "INTEGER")], [
            dict(fid=400, geom=_rect(40, 67, -27, 10), intersection_type_fid=1)]),
        "carpark_areas": ("POLYGON", [], [dict(fid=500, geom=_rect(-40, -10, 5, 25))]),
    }


def gpkg_blob(geom: shapely.Geometry, srs_id: int = 4326) -> bytes:
    """GeoPackage geometry: 'GP', version 0, flags (little endian, XY envelope), srs id, envelope, WKB."""
    minx, miny, maxx, maxy = shapely.bounds(geom)
    header = b"GP" + bytes([0, 0b0000_0011]) + struct.pack("<i4d", srs_id, minx, maxx, miny, maxy)
    return header + shapely.to_wkb(geom, byte_order=1)


def _to_lonlat(geom: shapely.Geometry) -> shapely.Geometry:
    return shapely.transform(geom, lambda c: np.stack(utm_to_lonlat(c[:, 0], c[:, 1], ZONE), axis=1))


def write_gpkg(path: Path, layers: dict, projected: str = "epsg:32611") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with sqlite3.connect(path) as conn:
        conn.executescript("""
            CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER PRIMARY KEY,
                organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL,
                description TEXT);
            CREATE TABLE gpkg_contents (table_name TEXT PRIMARY KEY, data_type TEXT NOT NULL, identifier TEXT,
                description TEXT DEFAULT '', last_change DATETIME, min_x DOUBLE, min_y DOUBLE, max_x DOUBLE,
                max_y DOUBLE, srs_id INTEGER);
            CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL,
                geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL);
            INSERT INTO gpkg_spatial_ref_sys VALUES ('Undefined cartesian SRS', -1, 'NONE', -1, 'undefined', ''),
                ('Undefined geographic SRS', 0, 'NONE', 0, 'undefined', ''),
                ('WGS 84 geodetic', 4326, 'EPSG', 4326, 'GEOGCS["WGS 84"]', '');
            CREATE TABLE meta (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, key TEXT, value TEXT);
            INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES ('meta', 'attributes', 'meta');
        """)
        conn.executemany("INSERT INTO meta (key, value) VALUES (?, ?)",
                         [("projectedCoordSystem", projected), ("geographicCoordSystem", "epsg:4326")])
        for layer, (gtype, cols, rows) in layers.items():
            col_sql = "".join(f", {name} {sql}" for name, sql in cols)
            conn.execute(f"CREATE TABLE {layer} (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "
                         f"geom {gtype}{col_sql})")
            conn.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, srs_id) "
                         "VALUES (?, 'features', ?, 4326)", (layer, layer))
            conn.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, 4326, 0, 0)", (layer, gtype))
            names = ["fid", "geom", *[c for c, _ in cols]]
            conn.executemany(
                f"INSERT INTO {layer} ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})",
                [[r["fid"], gpkg_blob(_to_lonlat(r["geom"])), *[r[c] for c, _ in cols]] for r in rows])


# ------------------------------------------------------------------------------------------------ the log

def _quaternion(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(w, x, y, z) of R = R_x(roll) R_y(pitch) R_z(yaw), pyquaternion's yaw_pitch_roll convention."""
    def axis(angle, i):
        q = np.zeros(4)
        q[0], q[1 + i] = np.cos(angle / 2), np.sin(angle / 2)
        return q

    def mul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])

    return mul(mul(axis(roll, 0), axis(pitch, 1)), axis(yaw, 2))


def _objects(k: int) -> list[tuple[str, str, float, float, float, np.ndarray, np.ndarray]]:
    """(track token, class, s, d, heading, (l, w, h), global velocity) of the objects seen in frame k."""
    along = np.array([np.cos(THETA), np.sin(THETA)])
    out = [("veh1", "vehicle", -40.0 + 2.0 * k, 1.75, THETA, np.array([4.5, 1.9, 1.6]), 4.0 * along)]
    if 8 <= k <= 12:
        out.append(("ped1", "pedestrian", -20.0 + 0.75 * k, 6.0, THETA, np.array([0.6, 0.6, 1.8]), 1.5 * along))
    if k == 10:
        out.append(("cone1", "traffic_cone", 10.0, -4.0, 0.0, np.array([0.4, 0.4, 0.7]), np.full(2, np.nan)))
    return out


def frame_token(k: int) -> str:
    return f"{0xA1B2C3D400000000 + k:016x}"


def _frame(k: int) -> dict:
    ego_xy = to_utm(ego_s(k), EGO_D)
    q = _quaternion(THETA, EGO_PITCH, EGO_ROLL)
    e2g = np.eye(4)
    e2g[:2, 3] = ego_xy
    cams = {cam: dict(data_path=f"{LOG_NAME}/{cam}/{0xC0FFEE0000000000 + 256 * k + i:016x}.jpg",
                      sensor2lidar_rotation=np.eye(3), sensor2lidar_translation=np.zeros(3),
                      cam_intrinsic=np.diag([1545.0, 1545.0, 1.0]), distortion=np.zeros(5))
            for i, cam in enumerate(ALL_CAMERAS)}
    rot = np.array([[np.cos(THETA), np.sin(THETA)], [-np.sin(THETA), np.cos(THETA)]])  # global -> ego
    boxes, names, vel, tokens = [], [], [], []
    for token, cls, s, d, heading, size, v in _objects(k):
        local = rot @ (to_utm(s, d) - ego_xy)
        boxes.append([local[0], local[1], 0.8, *size, heading - THETA])
        names.append(cls)
        vel.append([*(rot @ v), 0.0])
        tokens.append(token)
    command = np.array([1, 0, 0, 0] if k == 4 else [0, 1, 0, 0])
    can_bus = np.zeros(18)
    can_bus[:3], can_bus[3:7], can_bus[13] = [*ego_xy, 0.0], q, EGO_SPEED
    return {
        "token": frame_token(k), "frame_idx": k, "timestamp": T_START_US + 500_000 * k, "log_name": LOG_NAME,
        "log_token": "5f1e2d3c4b5a6978", "scene_name": f"log-0001-scene-{k // 10:04d}",
        "scene_token": f"{k // 10:016x}", "map_location": LOCATION, "roadblock_ids": [] if k == 5 else list(ROUTE),
        "vehicle_name": "veh-35", "can_bus": can_bus,
        "lidar_path": f"{LOG_NAME}/MergedPointCloud/{frame_token(k)}.pcd",
        "lidar2ego_translation": np.array([1.5, 0.0, 1.9]), "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
        "ego2global_translation": can_bus[:3], "ego2global_rotation": can_bus[3:7],
        "ego_dynamic_state": [EGO_SPEED, 0.0, 0.0, 0.0], "traffic_lights": [(2001, False)],
        "driving_command": command, "cams": cams,
        "sample_prev": frame_token(k - 1) if k else None,
        "sample_next": frame_token(k + 1) if k < N_FRAMES - 1 else None,
        "ego2global": e2g, "lidar2ego": np.eye(4), "lidar2global": e2g,
        "anns": {"gt_boxes": np.array(boxes).reshape(-1, 7), "gt_names": np.array(names),
                 "gt_velocity_3d": np.array(vel).reshape(-1, 3), "instance_tokens": [f"{t}-{k}" for t in tokens],
                 "track_tokens": tokens},
    }


@dataclass
class Workspace:
    root: Path
    log: Path
    map: Path
    blobs: Path

    def frames(self) -> list[dict]:
        return pickle.loads(self.log.read_bytes())

    def write_frames(self, frames: list[dict]) -> None:
        self.log.write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))

    def image(self, k: int, camera: str) -> Path:
        return self.blobs / self.frames()[k]["cams"][camera]["data_path"]


def write_workspace(root: Path, *, with_images: bool = True) -> Workspace:
    maps = root / "maps"
    maps.mkdir(parents=True)
    (maps / "nuplan-maps-v1.0.json").write_text(json.dumps(
        {LOCATION: {"version": MAP_VERSION_DIR, "layers": {}}, "us-ma-boston": {"version": "9.12.1817", "layers": {}}}))
    gpkg = maps / LOCATION / MAP_VERSION_DIR / "map.gpkg"
    write_gpkg(gpkg, map_layers())
    log = root / "navsim_logs" / SPLIT / f"{LOG_NAME}.pkl"
    log.parent.mkdir(parents=True)
    frames = [_frame(k) for k in range(N_FRAMES)]
    log.write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
    blobs = root / "sensor_blobs" / SPLIT
    if with_images:
        for k, frame in enumerate(frames):
            for cam, info in frame["cams"].items():
                path = blobs / info["data_path"]
                path.parent.mkdir(parents=True, exist_ok=True)
                Image.new("RGB", IMAGE_SIZE, camera_colour(cam, k)).save(path, quality=95)
    return Workspace(root, log, gpkg, blobs)
