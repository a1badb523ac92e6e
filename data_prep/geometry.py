"""SE(2) helpers: angles, frame changes of points, poses and vectors (x forward, y left, radians).

A pose is (x, y, heading). `to_local(..., origin)` expresses global quantities in the frame of `origin`:
points are shifted then rotated by -heading, headings are differenced and wrapped, free vectors
(velocities, accelerations) are only rotated.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(angle: float) -> np.ndarray:
    """(2, 2) matrix that rotates column vectors by +angle."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def rotate(vectors: np.ndarray, angle: float) -> np.ndarray:
    """Rotate (..., 2) vectors by +angle."""
    return np.asarray(vectors) @ rotation(angle).T


def points_to_local(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(..., 2) global points -> the frame of origin (x, y, heading)."""
    return rotate(np.asarray(points) - origin[:2], -origin[2])


def poses_to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(..., 3) global poses -> the frame of origin, heading wrapped."""
    poses = np.asarray(poses)
    out = np.empty(poses.shape, dtype=np.float64)
    out[..., :2] = points_to_local(poses[..., :2], origin)
    out[..., 2] = wrap_angle(poses[..., 2] - origin[2])
    return out

