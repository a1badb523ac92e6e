"""Every PDMS sub-metric of a batch of simulated rollouts, each proposal on its own.

Only ego progress is normalised across proposals; that happens in pipeline.pdms.scorer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.pdms import constants as C
from pipeline.pdms.comfort import ComfortFilters
from pipeline.pdms.geometry import ego_footprint
from pipeline.pdms.nc import no_at_fault_collisions
from pipeline.pdms.progress import driving_direction_compliance, progress_m
from pipeline.pdms.scoring_scene import ScoringScene
from pipeline.pdms.ttc import time_to_collision


@dataclass
class ProposalMetrics:
    """Sub-metrics of N proposals; arrays of shape (N,) unless noted."""

    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ttc: np.ndarray
    c: np.ndarray
    progress_m: np.ndarray  # raw progress along the centreline, clipped at 0
    collision_time_idx: np.ndarray  # first at-fault collision step, inf if none
    ttc_time_idx: np.ndarray  # first TTC infraction step, inf if none
    comfort_tests: np.ndarray  # (N, 6) bool, constants.COMFORT_TESTS
    multiple_lanes: np.ndarray  # (N, T) bool
    non_drivable: np.ndarray  # (N, T) bool
    oncoming: np.ndarray  # (N, T) bool
    contacts: list[list[dict]]  # first contact with each object (debugging)
    ttc_hits: list[list[dict]]  # first TTC hit with each object (debugging)

    def __len__(self) -> int:
        return len(self.nc)


def evaluate(scene: ScoringScene, states: np.ndarray, filters: ComfortFilters) -> ProposalMetrics:
    """states (N, 41, 11) simulated rollouts in the scene's frame -> their sub-metrics."""
    states = np.asarray(states, np.float64)
    if states.ndim != 3 or states.shape[1:] != (C.NUM_STATES, C.STATE_SIZE):
        raise ValueError(f"states must have shape (N, {C.NUM_STATES}, {C.STATE_SIZE}), got {states.shape}")
    ego = scene.ego
    corners, centers = ego_footprint(states, ego.length, ego.width, ego.rear_axle_to_center)
    areas = scene.areas.ego_areas(corners, centers, states[..., :2])
    collisions = no_at_fault_collisions(scene, states, corners, areas)
    ttc = time_to_collision(scene, states, corners, areas)
    comfort = filters.tests(states)
    return ProposalMetrics(
        nc=collisions.score,
        dac=np.where(areas.non_drivable.any(axis=1), 0.0, 1.0),
        ddc=driving_direction_compliance(centers, areas.oncoming),
        ttc=ttc.score,
        c=comfort.all(axis=1).astype(np.float64),
        progress_m=progress_m(scene.centerline_line, centers),
        collision_time_idx=collisions.time_idx,
        ttc_time_idx=ttc.time_idx,
        comfort_tests=comfort,
        multiple_lanes=areas.multiple_lanes,
        non_drivable=areas.non_drivable,
        oncoming=areas.oncoming,
        contacts=collisions.contacts,
        ttc_hits=ttc.hits,
    )
