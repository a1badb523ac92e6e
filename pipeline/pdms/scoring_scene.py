"""What the PDM scorer needs of a scene, in any frame: NAVSIM's metric cache, without nuPlan objects.

Golden scenes are built in the global frame, Samples in the ego frame (pipeline.pdms.sample_scene); the
scorer does not care which.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from pipeline.pdms.areas import MapAreas
from pipeline.pdms.constants import STATE_SIZE
from pipeline.pdms.observation import Objects
from pipeline.scene import EgoParams


@dataclass
class ScoringScene:
    ego_state: np.ndarray  # (11,) initial rear-axle state (PDM state vector; velocity/accel in the body frame)
    ego: EgoParams
    objects: Objects  # frame k at t0 + 0.1 k s; frames 0..49 are looked at
    areas: MapAreas
    centerline: np.ndarray  # (R, 2) the route centreline ego progress is measured along
    timestamp_us: int = 0  # t0; only the microsecond truncation of NAVSIM's time stamps depends on it
    # (P, 2) rings of the on-route lane connectors whose light is red at t0: PDM-Closed stops at them; the
    # scorer's own collision and TTC checks never look at them (NAVSIM skips its "red_light" tokens there)
    red_lights: list[np.ndarray] = field(default_factory=list)
    centerline_line: shapely.LineString = field(init=False, repr=False)
    object_corners: np.ndarray = field(init=False, repr=False)  # (A, F, 4, 2)
    object_bounds: np.ndarray = field(init=False, repr=False)  # (A, F, 4) xmin, ymin, xmax, ymax

    def __post_init__(self) -> None:
        self.ego_state = np.asarray(self.ego_state, np.float64)
        if self.ego_state.shape != (STATE_SIZE,) or not np.all(np.isfinite(self.ego_state)):
            raise ValueError(f"ego_state must be {STATE_SIZE} finite numbers, got {self.ego_state}")
        line = np.asarray(self.centerline, np.float64)
        if line.ndim != 2 or line.shape[1] != 2 or len(line) < 2 or not np.all(np.isfinite(line)):
            raise ValueError(f"centerline must be (R >= 2, 2) finite points, got shape {line.shape}")
        self.centerline = line
        self.centerline_line = shapely.LineString(line)
        self.object_corners = self.objects.corners()
        self.object_bounds = np.concatenate([self.object_corners.min(axis=-2), self.object_corners.max(axis=-2)], -1)
