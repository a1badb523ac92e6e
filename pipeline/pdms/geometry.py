"""Angles, SE(2) poses and box corners, with the formulas NAVSIM/nuPlan use (so rounding matches theirs)."""

from __future__ import annotations

import functools

import numpy as np

HALF_PI = np.pi / 2.0


def normalize_angle(a: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi] via atan2 (PDM's `normalize_angle`)."""
    return np.arctan2(np.sin(a), np.cos(a))


def principal_value(a: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi) (nuPlan's `principal_value`, used by the bicycle model and trajectory interpolation)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def relative_to_absolute(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Compose relative poses (..., 3) with an origin pose (3,) as SE(2) matrices, heading from the product."""
    c0, s0 = np.cos(origin[2]), np.sin(origin[2])
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    x = c0 * poses[..., 0] + -s0 * poses[..., 1] + origin[0]
    y = s0 * poses[..., 0] + c0 * poses[..., 1] + origin[1]
    heading = np.arctan2(s0 * c + c0 * s, c0 * c + -s0 * s)
    return np.stack([x, y, heading], axis=-1)


def translate_lon_lat(xy: np.ndarray, heading: np.ndarray, lon: float, lat: float) -> np.ndarray:
    """Points (..., 2) moved `lon` along and `lat` left of the heading (nuPlan's `translate_lon_and_lat`)."""
    dx = lat * np.cos(heading + HALF_PI) + lon * np.cos(heading)
    dy = lat * np.sin(heading + HALF_PI) + lon * np.sin(heading)
    return xy + np.stack([dx, dy], axis=-1)


def box_corners(center: np.ndarray, heading: np.ndarray, half_length, half_width) -> np.ndarray:
    """(..., 2) centres -> (..., 4, 2) corners in polygon order FL, RL, RR, FR.

    half_length / half_width are scalars or arrays broadcastable to heading's shape.
    """
    hl = np.asarray(half_length, np.float64)
    hw = np.asarray(half_width, np.float64)
    c, s = np.cos(heading), np.sin(heading)
    cl, sl = np.cos(heading + HALF_PI), np.sin(heading + HALF_PI)
    corners = []
    for lon_sign, lat_sign in ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)):
        lon, lat = lon_sign * hl, lat_sign * hw
        corners.append(np.stack([center[..., 0] + (lat * cl + lon * c), center[..., 1] + (lat * sl + lon * s)], -1))
    return np.stack(corners, axis=-2)


def _extent(shape: np.ndarray, ux: np.ndarray, uy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projections of the vertices of shape (K, V, 2) on unit axes (K, M) -> their (min, max), each (K, M)."""
    proj = [shape[:, v, 0, None] * ux + shape[:, v, 1, None] * uy for v in range(shape.shape[1])]
    return functools.reduce(np.minimum, proj), functools.reduce(np.maximum, proj)


def convex_sat(p: np.ndarray, q: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Separating-axis test of convex shapes p (K, Vp, 2) and q (K, Vq, 2) on candidate axes (K, M, 2),
    which must include every edge normal of both. Boundary contact counts as intersecting.

    Returns (decided, intersects), both (K,). `decided` is False where the deciding margin is within the
    floating-point error bound of the projections; those pairs must be settled exactly (shapely).
    """
    if len(p) == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    eps = 1e-12 * (1.0 + max(np.abs(p).max(), np.abs(q).max()))
    length = np.hypot(axes[..., 0], axes[..., 1])
    ux, uy = axes[..., 0] / length, axes[..., 1] / length
    p_lo, p_hi = _extent(p, ux, uy)
    q_lo, q_hi = _extent(q, ux, uy)
    gap = functools.reduce(np.maximum, list(np.maximum(q_lo - p_hi, p_lo - q_hi).T))  # (K,) worst axis
    return (gap > eps) | (gap < -eps), gap < -eps


def rects_intersect_sat(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """convex_sat for rectangles (K, 4, 2): their two edge directions are all the normals needed."""
    axes = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], q[:, 1] - q[:, 0], q[:, 2] - q[:, 1]], axis=1)
    return convex_sat(p, q, axes)


def segment_rect_intersect_sat(seg: np.ndarray, rect: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """convex_sat for segments (K, 2, 2) against rectangles (K, 4, 2)."""
    d = seg[:, 1] - seg[:, 0]
    axes = np.stack([np.stack([-d[:, 1], d[:, 0]], -1), rect[:, 1] - rect[:, 0], rect[:, 2] - rect[:, 1]], axis=1)
    return convex_sat(seg, rect, axes)


def ego_footprint(states: np.ndarray, length: float, width: float,
                  rear_axle_to_center: float) -> tuple[np.ndarray, np.ndarray]:
    """Rear-axle states (..., >=3) -> corners (..., 4, 2) FL, RL, RR, FR and box centres (..., 2) (§6)."""
    heading = states[..., 2]
    centers = states[..., :2] + np.stack([np.cos(heading), np.sin(heading)], axis=-1) * rear_axle_to_center
    return box_corners(centers, heading, length / 2, width / 2), centers


def relative_angle(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Angle between each pose's heading and the direction to a point, in [0, pi] (nuPlan's
    `get_agent_relative_angle`: NaN where the point coincides with the pose or rounding pushes the cosine
    past 1, and then neither 'ahead' nor 'behind' holds, as in NAVSIM)."""
    vector = points - poses[..., :2]
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = vector / np.linalg.norm(vector, axis=-1, keepdims=True)
        return np.arccos(np.cos(poses[..., 2]) * unit[..., 0] + np.sin(poses[..., 2]) * unit[..., 1])


def absolute_to_relative(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Poses (..., 3) -> the frame of origin (3,): R(-h0) (p - p0), heading difference wrapped."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = poses[..., 0] - origin[0], poses[..., 1] - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, normalize_angle(poses[..., 2] - origin[2])], axis=-1)
