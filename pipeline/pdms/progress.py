"""Ego progress along the route (§10) and driving-direction compliance (§9), both on the box centre."""

from __future__ import annotations

import numpy as np
import shapely

from pipeline.pdms import constants as C


def progress_m(centerline: shapely.LineString, centers: np.ndarray) -> np.ndarray:
    """centers (N, T, 2) -> (N,) arc length gained from the first to the last step, clipped at 0."""
    start = shapely.line_locate_point(centerline, shapely.points(centers[:, 0]))
    end = shapely.line_locate_point(centerline, shapely.points(centers[:, -1]))
    return np.clip(end - start, 0.0, None)


def driving_direction_compliance(centers: np.ndarray, oncoming: np.ndarray) -> np.ndarray:
    """centers (N, T, 2), oncoming (N, T) -> (N,) in {0, 0.5, 1}.

    The distance driven while the centre is in no on-route lane, summed over any 11 consecutive samples
    (1 s); its maximum below 2 m gives 1, below 6 m 0.5, else 0.
    """
    step = np.zeros(centers.shape[:2])
    step[:, 1:] = ((centers[:, 1:] - centers[:, :-1]) ** 2.0).sum(axis=-1) ** 0.5
    step[~oncoming] = 0.0
    padded = np.pad(step, [(0, 0), (C.DDC_WINDOW_STEPS, 0)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, C.DDC_WINDOW_STEPS + 1, axis=1).sum(axis=-1)
    worst = windows.max(axis=1)
    return np.where(worst < C.DDC_COMPLIANCE_M, 1.0, np.where(worst < C.DDC_VIOLATION_M, 0.5, 0.0))
