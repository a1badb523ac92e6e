"""Pinhole camera views rendered from a vector scene, for sources that have no camera images.

Each camera sits on the ego (`camera_x_m` ahead of the rear axle, `camera_height_m` above the ground), turned by its
yaw from the ego heading and pitched down by `camera_pitch_deg`; `fov_deg` is the horizontal field of view. A frame
is drawn back to front with Pillow: sky and off-road ground, the drivable surface, the lanes a red light closes (their
polygons painted red: a stop line or a signal head would be a pixel or two at these resolutions), lane lines, then
agent cuboids
(painter's algorithm, farthest box first; within a convex box only the faces turned towards the camera are drawn, and
they never overlap). Ground geometry is clipped to the camera's visible ground wedge in the bird's-eye view before
projection; cuboid faces are clipped against the near plane in camera coordinates, so geometry that crosses behind
the camera projects correctly. Drawn at `supersample` times the resolution and box-filtered down.

Camera coordinates: x right, y down, z along the optical axis. World: the sample frame (x forward, y left, z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from PIL import Image, ImageDraw

from pipeline.config import RenderConfig
from pipeline.scene import AGENT_TYPES, DRIVABLE_POLYGON_TYPES, LANE_POLYGON_TYPES, MapData

NEAR_M = 0.1  # near clipping plane

SKY = (150, 190, 230)
OFF_ROAD = (96, 112, 78)
ROAD = {"ROADBLOCK": (72, 72, 78), "INTERSECTION": (72, 72, 78), "CARPARK_AREA": (95, 95, 100)}
LANE_LINE = (225, 225, 215)
RED_LIGHT_LANE = (170, 40, 40)
AGENT_COLOUR = {
    "VEHICLE": (40, 90, 200),
    "PEDESTRIAN": (230, 60, 60),
    "BICYCLE": (230, 150, 40),
    "TRAFFIC_CONE": (255, 120, 0),
    "BARRIER": (210, 210, 210),
    "CZONE_SIGN": (240, 220, 40),
    "GENERIC_OBJECT": (150, 80, 170),
}
# Brightness of a cuboid face by its outward normal: top, front/back (box x), left/right (box y).
SHADE_TOP, SHADE_END, SHADE_SIDE = 1.0, 0.78, 0.6
EDGE_DARKEN = 0.45


@dataclass
class CameraFrame:
    ego_pose: np.ndarray  # (3,) rear-axle x, y, heading of the ego in the sample frame at that time
    boxes: np.ndarray  # (N, 6) x, y, heading, length, width, height of other objects (box centre), sample frame
    types: np.ndarray  # (N,) int8 index into AGENT_TYPES
    red_lights: list[str] | None = None  # lanes whose light is red at this frame; None: the map's red_lights


@dataclass(frozen=True)
class Camera:
    """One pinhole camera at one frame: its pose in the sample frame and intrinsics in (supersampled) pixels."""

    x: float
    y: float
    z: float
    yaw: float
    pitch: float  # down is positive
    focal: float
    cx: float
    cy: float
    width: int
    height: int
    max_distance: float

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) sample-frame points -> (..., 3) camera coordinates."""
        dx, dy, dz = points[..., 0] - self.x, points[..., 1] - self.y, points[..., 2] - self.z
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        forward, left = c * dx + s * dy, -s * dx + c * dy
        cp, sp = np.cos(self.pitch), np.sin(self.pitch)
        return np.stack([-left, -(forward * sp + dz * cp), forward * cp - dz * sp], axis=-1)

    def project(self, cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera coordinates with z > 0 -> (..., 2) image coordinates (u right, v down; pixel (i, j)
        covers [i, i + 1) x [j, j + 1))."""
        return np.stack(
            [self.cx + self.focal * cam[..., 0] / cam[..., 2], self.cy + self.focal * cam[..., 1] / cam[..., 2]], -1
        )

    def horizon_row(self) -> float:
        return self.cy - self.focal * np.tan(self.pitch)

    def ground_wedge(self) -> shapely.Polygon:
        """The part of the ground plane the camera can see (near, far and side planes), in the sample frame.

        A ground point `f` metres ahead and `l` to the left has camera depth f cos(pitch) + z sin(pitch) and
        |x_cam| = |l|; it is in view where depth >= near and |l| <= depth * tan(fov / 2) (plus a margin: whatever
        the wedge lets through beyond the image edge is cut by the rasteriser).
        """
        cp, sp = np.cos(self.pitch), np.sin(self.pitch)
        tan_half = (self.width / 2.0) / self.focal * 1.05
        f_near = (NEAR_M - self.z * sp) / cp
        f_far = max(self.max_distance, f_near + 1.0)
        fs = np.array([f_near, f_far, f_far, f_near])
        ls = np.array([-1.0, -1.0, 1.0, 1.0]) * (fs * cp + self.z * sp) * tan_half
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return shapely.Polygon(np.stack([self.x + c * fs - s * ls, self.y + s * fs + c * ls], -1))


@dataclass(frozen=True)
class Rig:
    """The camera settings of a RenderConfig, validated and read once (plain numbers, supersampled pixels)."""

    width: int
    height: int
    supersample: int
    focal: float
    yaws: tuple[float, ...]  # radians, from the ego heading, left positive
    mount_x: float
    mount_z: float
    pitch: float
    max_distance: float

    @staticmethod
    def from_config(cfg: RenderConfig) -> Rig:
        s = cfg.supersample
        return Rig(
            width=cfg.width * s,
            height=cfg.height * s,
            supersample=s,
            focal=float(cfg.width * s / 2.0 / np.tan(np.radians(cfg.fov_deg) / 2.0)),
            yaws=tuple(float(np.radians(y)) for y in cfg.camera_yaws_deg),
            mount_x=cfg.camera_x_m,
            mount_z=cfg.camera_height_m,
            pitch=float(np.radians(cfg.camera_pitch_deg)),
            max_distance=cfg.max_distance_m,
        )

    def cameras_at(self, ego_pose: np.ndarray) -> list[Camera]:
        """The cameras mounted on the ego at one rear-axle pose (sample frame), in config order."""
        x, y, h = (float(v) for v in ego_pose)
        mx, my = x + self.mount_x * np.cos(h), y + self.mount_x * np.sin(h)
        return [
            Camera(x=mx, y=my, z=self.mount_z, yaw=h + yaw, pitch=self.pitch, focal=self.focal, cx=self.width / 2.0,
                   cy=self.height / 2.0, width=self.width, height=self.height, max_distance=self.max_distance)
            for yaw in self.yaws
        ]


def clip_near(ring: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (P, 3) in camera coordinates against the plane z = NEAR_M."""
    d = ring[:, 2] - NEAR_M
    inside = d >= 0
    if inside.all():
        return ring
    if not inside.any():
        return ring[:0]
    nxt, d_next = np.roll(ring, -1, axis=0), np.roll(d, -1)
    crossing = inside != np.roll(inside, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crossing, d / (d - d_next), 0.0)
    cut = ring + t[:, None] * (nxt - ring)
    # Edge i emits its start vertex if inside, then its crossing point: the cyclic order of the clipped ring.
    return np.stack([ring, cut], axis=1)[np.stack([inside, crossing], axis=1)]


@dataclass
class GroundLayer:
    """The map's ground geometry as shapely arrays, built once per render call and shared by every camera."""

    surfaces: np.ndarray  # shapely Polygons of the drivable area
    surface_colours: list[tuple[int, int, int]]
    lines: np.ndarray  # shapely LineStrings of lane boundaries
    lane_rings: dict[str, list[np.ndarray]]  # lane / lane connector id -> its polygons' rings

    @staticmethod
    def from_map(map_data: MapData) -> GroundLayer:
        drivable = [p for p in map_data.polygons if p.type in DRIVABLE_POLYGON_TYPES and len(p.exterior) >= 3]
        surfaces = _object_array([shapely.Polygon(np.asarray(p.exterior, np.float64)) for p in drivable])
        invalid = ~shapely.is_valid(surfaces)
        if invalid.any():
            surfaces[invalid] = shapely.make_valid(surfaces[invalid])
        return GroundLayer(
            surfaces=surfaces,
            surface_colours=[ROAD[p.type] for p in drivable],
            lines=_object_array([shapely.LineString(line) for line in lane_boundaries(map_data)]),
            lane_rings=_lane_rings(map_data),
        )

    def red_lanes(self, red_lights: list[str]) -> np.ndarray:
        """The polygons of the lanes in `red_lights` (made valid: they are drawn clipped to the camera's wedge)."""
        rings = [ring for lane in red_lights for ring in self.lane_rings.get(lane, [])]
        return _object_array([shapely.make_valid(shapely.Polygon(ring)) for ring in rings])


def _lane_rings(map_data: MapData) -> dict[str, list[np.ndarray]]:
    out: dict[str, list[np.ndarray]] = {}
    for p in map_data.polygons:
        if p.type in LANE_POLYGON_TYPES and len(p.exterior) >= 3:
            out.setdefault(p.id, []).append(np.asarray(p.exterior, np.float64))
    return out


def _object_array(geoms: list) -> np.ndarray:
    out = np.empty(len(geoms), dtype=object)
    out[:] = geoms
    return out


def lane_boundaries(map_data: MapData) -> list[np.ndarray]:
    """Painted lane lines: each LANE polygon's outline without its end caps, as polylines (K, 2).

    A lane polygon's outline is its left and right boundary joined by a cap at each end of the centreline. Cap edges
    are the ones whose midpoint lies close to a centreline end (boundary edges are half a lane width away from it);
    removing them leaves the two boundary polylines. Lane connectors (inside junctions) get no painted lines.
    """
    centrelines = {lane.id: np.asarray(lane.centerline, np.float64) for lane in map_data.lanes}
    out: list[np.ndarray] = []
    for poly in map_data.polygons:
        centre = centrelines.get(poly.id)
        if poly.type != "LANE" or centre is None or len(centre) < 2 or len(poly.exterior) < 3:
            continue
        ring = np.asarray(poly.exterior, np.float64)
        if (ring[0] == ring[-1]).all():
            ring = ring[:-1]
        closed = np.concatenate([ring, ring[:1]])
        x, y = closed[:, 0], closed[:, 1]
        area = 0.5 * abs(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))
        width = area / max(np.linalg.norm(np.diff(centre, axis=0), axis=1).sum(), 1e-6)
        mid = (closed[:-1] + closed[1:]) / 2.0
        to_end = np.minimum(np.linalg.norm(mid - centre[0], axis=1), np.linalg.norm(mid - centre[-1], axis=1))
        keep = to_end > 0.3 * width
        if keep.all() or not keep.any():
            continue
        # Start the ring just after a cap edge, then cut it into the runs of kept edges.
        shift = int(np.flatnonzero(~keep)[0]) + 1
        order = (np.arange(len(ring) + 1) + shift) % len(ring)
        closed = ring[order]
        edges = np.diff(np.concatenate([[0], keep[order[:-1]].astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            out.append(closed[a : b + 1])
    return out


# Cuboid corners: bottom ring then top ring, each (+l, +w), (+l, -w), (-l, -w), (-l, +w) in the box frame.
_CORNER_SIGNS = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]] * 2, np.float64) / 2.0
# Faces as corner indices, outward normals: +x (front), -x (back), +y (left), -y (right), top.
_FACES = np.array([[0, 1, 5, 4], [2, 3, 7, 6], [3, 0, 4, 7], [1, 2, 6, 5], [4, 5, 6, 7]])
_FACE_SHADE = np.array([SHADE_END, SHADE_END, SHADE_SIDE, SHADE_SIDE, SHADE_TOP])


def cuboid_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 6) x, y, heading, length, width, height -> (N, 8, 3) corners standing on the ground (z = 0)."""
    x, y, h, length, width, height = (boxes[:, i : i + 1] for i in range(6))
    lon, lat = _CORNER_SIGNS[None, :, 0] * length, _CORNER_SIGNS[None, :, 1] * width
    c, s = np.cos(h), np.sin(h)
    z = np.concatenate([np.zeros_like(height).repeat(4, 1), height.repeat(4, 1)], axis=1)
    return np.stack([x + c * lon - s * lat, y + s * lon + c * lat, z], axis=-1)


def render_cameras(map_data: MapData, frames: list[CameraFrame], cfg: RenderConfig) -> np.ndarray:
    """-> (len(frames), len(cfg.camera_yaws_deg), cfg.height, cfg.width, 3) uint8, cameras in config order
    (by default left-front, front, right-front)."""
    rig = Rig.from_config(cfg)
    ground = GroundLayer.from_map(map_data)
    s = rig.supersample
    out = np.empty((len(frames), len(rig.yaws), rig.height // s, rig.width // s, 3), np.uint8)
    for f, frame in enumerate(frames):
        boxes, types = _checked_boxes(frame)
        corners = cuboid_corners(boxes)
        for c, cam in enumerate(rig.cameras_at(np.asarray(frame.ego_pose, np.float64))):
            image = Image.new("RGB", (cam.width, cam.height), OFF_ROAD)
            draw = ImageDraw.Draw(image)
            sky_rows = int(np.clip(np.ceil(cam.horizon_row() - 0.5), 0, cam.height))  # rows whose centre is above
            if sky_rows:
                draw.rectangle([0, 0, cam.width - 1, sky_rows - 1], fill=SKY)
            red = map_data.red_lights if frame.red_lights is None else frame.red_lights
            _draw_ground(draw, cam, ground, ground.red_lanes(red), line_width=s)
            _draw_boxes(draw, cam, boxes, types, corners)
            if s > 1:
                image = image.reduce(s)
            out[f, c] = np.asarray(image)
    return out


def _draw_ground(draw: ImageDraw.ImageDraw, cam: Camera, ground: GroundLayer, red_lanes: np.ndarray,
                 line_width: int) -> None:
    wedge = cam.ground_wedge()
    _draw_surfaces(draw, cam, wedge, ground.surfaces, ground.surface_colours)
    _draw_surfaces(draw, cam, wedge, red_lanes, [RED_LIGHT_LANE] * len(red_lanes))
    if len(ground.lines):
        parts = shapely.get_parts(shapely.intersection(ground.lines, wedge))
        parts = parts[shapely.get_type_id(parts) == shapely.GeometryType.LINESTRING]
        for line, _ in _projected(cam, parts, np.zeros(len(parts), int)):
            if len(line) >= 2:
                draw.line(_pil(line), fill=LANE_LINE, width=line_width)


def _draw_surfaces(draw: ImageDraw.ImageDraw, cam: Camera, wedge: shapely.Polygon, surfaces: np.ndarray,
                   colours: list[tuple[int, int, int]]) -> None:
    if not len(surfaces):
        return
    parts, owner = shapely.get_parts(shapely.intersection(surfaces, wedge), return_index=True)
    polygons = shapely.get_type_id(parts) == shapely.GeometryType.POLYGON
    for ring, k in _projected(cam, shapely.get_exterior_ring(parts[polygons]), owner[polygons]):
        if len(ring) >= 3:
            draw.polygon(_pil(ring), fill=colours[k])


def _projected(cam: Camera, geoms: np.ndarray, owner: np.ndarray):
    """Yield (pixel coordinates (K, 2), owner index) for each ground-plane geometry, all projected in one go."""
    xy, index = shapely.get_coordinates(geoms, return_index=True)
    if len(xy) == 0:
        return
    pix = cam.project(cam.to_camera(np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)))
    splits = np.flatnonzero(np.diff(index)) + 1
    for pts, g in zip(np.split(pix, splits), index[np.concatenate([[0], splits])]):
        yield pts, int(owner[g])


def _draw_boxes(draw: ImageDraw.ImageDraw, cam: Camera, boxes: np.ndarray, types: np.ndarray, corners: np.ndarray):
    if len(boxes) == 0:
        return
    cam_pts = cam.to_camera(corners)  # (N, 8, 3)
    x, y, z = cam_pts[..., 0], cam_pts[..., 1], cam_pts[..., 2]
    tan_u, tan_v = (cam.width / 2.0) / cam.focal, (cam.height / 2.0) / cam.focal
    # Frustum culling: a box is out of view when all its corners lie outside one of the planes.
    outside = (
        (z < NEAR_M).all(1) | (x > z * tan_u).all(1) | (x < -z * tan_u).all(1) | (y > z * tan_v).all(1)
        | (y < -z * tan_v).all(1)
    )
    # The camera in each box's frame: which faces turn towards it, and how far the box is.
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    dx, dy = cam.x - boxes[:, 0], cam.y - boxes[:, 1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    half_l, half_w = boxes[:, 3] / 2.0, boxes[:, 4] / 2.0
    faces_visible = np.stack([lx > half_l, lx < -half_l, ly > half_w, ly < -half_w, cam.z > boxes[:, 5]], axis=1)
    distance = np.hypot(np.maximum(np.abs(lx) - half_l, 0.0), np.maximum(np.abs(ly) - half_w, 0.0))
    drawn = np.flatnonzero(~outside & (distance <= cam.max_distance))
    for i in drawn[np.argsort(-distance[drawn], kind="stable")]:
        base = np.asarray(AGENT_COLOUR[AGENT_TYPES[int(types[i])]], np.float64)
        edge = tuple(int(v) for v in base * EDGE_DARKEN)
        for face in np.flatnonzero(faces_visible[i]):
            ring = clip_near(cam_pts[i, _FACES[face]])
            if len(ring) >= 3:
                fill = tuple(int(v) for v in base * _FACE_SHADE[face])
                draw.polygon(_pil(cam.project(ring)), fill=fill, outline=edge)


def _pil(points: np.ndarray) -> list[float]:
    """Image coordinates -> Pillow's, which put integer coordinates at pixel centres."""
    return (points - 0.5).ravel().tolist()


def _checked_boxes(frame: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
    boxes = np.asarray(frame.boxes, np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 6)
    types = np.asarray(frame.types, np.int64).reshape(-1)
    if boxes.ndim != 2 or boxes.shape[1] != 6:
        raise ValueError(f"CameraFrame.boxes: expected shape (N, 6), got {boxes.shape}")
    if np.shape(frame.ego_pose) != (3,) or not np.isfinite(frame.ego_pose).all():
        raise ValueError(f"CameraFrame.ego_pose: expected 3 finite values, got {np.asarray(frame.ego_pose)!r}")
    if len(types) != len(boxes):
        raise ValueError(f"CameraFrame.types: expected {len(boxes)} entries (one per box), got {len(types)}")
    if not np.isfinite(boxes).all() or (boxes[:, 3:] <= 0).any():
        raise ValueError("CameraFrame.boxes: expected finite values and positive length, width, height")
    if ((types < 0) | (types >= len(AGENT_TYPES))).any():
        raise ValueError(f"CameraFrame.types: expected indices into AGENT_TYPES (0..{len(AGENT_TYPES) - 1})")
    return boxes, types
