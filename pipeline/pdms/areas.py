"""Which map areas the ego footprint is in at each step (navsim_pdms.md §6, §8, §11).

Point-in-polygon tests are strict, as NAVSIM's `shapely.vectorized.contains`: a point on a polygon's
boundary is outside. They run on shapely's prepared polygons (`contains_xy`) for the points inside each
polygon's bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from pipeline.scene import DRIVABLE_POLYGON_TYPES, LANE_POLYGON_TYPES, POLYGON_TYPES


@dataclass
class EgoAreas:
    """Per ego state (any leading shape S): NAVSIM's EgoAreaIndex flags, plus the intersection test of TTC."""

    multiple_lanes: np.ndarray  # corners in more than one lane polygon, and no lane polygon holds all four
    non_drivable: np.ndarray  # some corner in no ROADBLOCK / INTERSECTION / CARPARK_AREA polygon
    oncoming: np.ndarray  # centre in no on-route lane polygon
    in_intersection: np.ndarray  # rear axle inside an INTERSECTION polygon


class MapAreas:
    """The drivable-area map of a scene: typed polygons and the on-route lane ids."""

    def __init__(self, ids: list[str], types: list[str], exteriors: list[np.ndarray], route_lane_ids):
        bad = sorted({t for t in types if t not in POLYGON_TYPES})
        if bad:
            raise ValueError(f"map polygon types must be in {POLYGON_TYPES}, got {bad}")
        self.ids = list(ids)
        self.types = np.array(types, dtype=object)
        self.polygons = np.array([shapely.Polygon(np.asarray(e, np.float64)) for e in exteriors], dtype=object)
        self.route_lane_ids = frozenset(route_lane_ids)
        self._bounds = shapely.bounds(self.polygons) if len(self.polygons) else np.zeros((0, 4))
        is_lane = np.array([t in LANE_POLYGON_TYPES for t in types], bool)
        self.drivable = np.flatnonzero([t in DRIVABLE_POLYGON_TYPES for t in types])
        self.lanes = np.flatnonzero(is_lane)
        self.route_lanes = np.flatnonzero(is_lane & np.array([i in self.route_lane_ids for i in ids], bool))
        self.intersections = np.flatnonzero(self.types == "INTERSECTION")

    def contains(self, polygon_idx: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(P,) polygon indices, (M, 2) points -> (P, M) bool, strictly inside."""
        out = np.zeros((len(polygon_idx), len(points)), bool)
        if len(polygon_idx) == 0 or len(points) == 0:
            return out
        x, y = points[:, 0], points[:, 1]
        b = self._bounds[polygon_idx]
        in_box = (x >= b[:, 0:1]) & (x <= b[:, 2:3]) & (y >= b[:, 1:2]) & (y <= b[:, 3:4])
        for row in np.flatnonzero(in_box.any(axis=1)):
            poly = self.polygons[polygon_idx[row]]
            shapely.prepare(poly)  # idempotent; geometries come back unprepared from a pickle
            sel = np.flatnonzero(in_box[row])
            out[row, sel] = shapely.contains_xy(poly, x[sel], y[sel])
        return out

    def ego_areas(self, corners: np.ndarray, centers: np.ndarray, rear_axles: np.ndarray) -> EgoAreas:
        """corners (..., 4, 2), centers (..., 2), rear_axles (..., 2) -> flags of the leading shape (...)."""
        shape = centers.shape[:-1]
        centers, rear_axles = centers.reshape(-1, 2), rear_axles.reshape(-1, 2)
        s = len(centers)
        flat_corners = corners.reshape(-1, 2)
        lane_hits = self.contains(self.lanes, flat_corners).reshape(len(self.lanes), s, 4).sum(axis=-1)  # (L, S)
        multiple = ((lane_hits > 0).sum(axis=0) > 1) & np.all(lane_hits != 4, axis=0)
        drivable_hits = self.contains(self.drivable, flat_corners).reshape(len(self.drivable), s, 4)
        non_drivable = drivable_hits.any(axis=0).sum(axis=-1) < 4
        oncoming = ~self.contains(self.route_lanes, centers).any(axis=0)
        in_intersection = self.contains(self.intersections, rear_axles).any(axis=0)
        return EgoAreas(*(flag.reshape(shape) for flag in (multiple, non_drivable, oncoming, in_intersection)))
