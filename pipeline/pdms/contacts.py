"""Which ego boxes touch which object boxes: shapely `intersects` semantics, vectorised.

A bounding-box test over every (proposal, step, object) finds candidates; a separating-axis test on the
same corner coordinates settles nearly all of them, and shapely settles the few whose margin is within
floating-point error of zero, so the result is exactly shapely's (touching counts as intersecting).
"""

from __future__ import annotations

import functools

import numpy as np
import shapely

from pipeline.pdms.geometry import rects_intersect_sat, segment_rect_intersect_sat
from pipeline.pdms.scoring_scene import ScoringScene


def rects_intersect(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(K, 4, 2) rectangles -> (K,) bool, exactly shapely.intersects of the polygons they span."""
    decided, hit = rects_intersect_sat(p, q)
    undecided = np.flatnonzero(~decided)
    if len(undecided):
        hit[undecided] = shapely.intersects(shapely.polygons(p[undecided]), shapely.polygons(q[undecided]))
    return hit


def segments_intersect_rects(seg: np.ndarray, rect: np.ndarray) -> np.ndarray:
    """(K, 2, 2) segments, (K, 4, 2) rectangles -> (K,) bool, exactly shapely.intersects."""
    decided, hit = segment_rect_intersect_sat(seg, rect)
    undecided = np.flatnonzero(~decided)
    if len(undecided):
        hit[undecided] = shapely.intersects(shapely.linestrings(seg[undecided]),
                                            shapely.polygons(rect[undecided]))
    return hit


def box_contacts(scene: ScoringScene, ego_corners: np.ndarray, frames: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ego_corners (N, K, 4, 2); frames (K,) the observation frame each of the K columns is compared with.

    Returns index arrays (proposal, column, object) of intersecting pairs, ordered by proposal, then
    column, then object. Ignored objects and frames where an object is absent never count.
    """
    objects = scene.objects
    empty = np.zeros(0, np.int64)
    in_range = frames < objects.frames
    if len(objects) == 0 or not in_range.any():
        return empty, empty, empty
    frames = np.minimum(frames, objects.frames - 1)
    corners = [ego_corners[..., i, :] for i in range(4)]
    lo, hi = functools.reduce(np.minimum, corners), functools.reduce(np.maximum, corners)  # (N, K, 2)
    ob = scene.object_bounds[:, frames]  # (A, K, 4)
    present = (objects.valid[:, frames] & ~objects.ignored[:, None] & in_range[None]).T  # (K, A)
    overlap = (
        (lo[..., 0, None] <= ob[..., 2].T) & (ob[..., 0].T <= hi[..., 0, None])
        & (lo[..., 1, None] <= ob[..., 3].T) & (ob[..., 1].T <= hi[..., 1, None])
        & present
    )
    n, k, a = np.nonzero(overlap)
    hit = rects_intersect(ego_corners[n, k], scene.object_corners[a, frames[k]])
    return n[hit], k[hit], a[hit]
