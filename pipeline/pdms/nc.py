"""NC, no at-fault collisions (navsim_pdms.md §7).

Every step t = 0..40 counts, t = 0 included. A contact is classified, in order: the ego is stopped
(<= 0.05 m/s); the object is stopped (static class, or slow at its first appearance); the object's centre is
behind the ego rear axle (> 150 deg); the ego's front bumper FL-FR touches it; otherwise lateral. Stopped
objects, front-bumper contacts, and lateral ones while the ego straddles lanes or leaves the drivable area
are at fault: NC drops to 0 for an agent class, 0.5 for a static class. Any other contact excuses the ego
for that object for the rest of the rollout (the object joins the proposal's ignore list).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.pdms import constants as C
from pipeline.pdms.areas import EgoAreas
from pipeline.pdms.contacts import box_contacts, segments_intersect_rects
from pipeline.pdms.geometry import relative_angle
from pipeline.pdms.scoring_scene import ScoringScene
from pipeline.scene import AGENT_TYPES

COLLISION_TYPES = ("STOPPED_EGO_COLLISION", "STOPPED_TRACK_COLLISION", "ACTIVE_FRONT_COLLISION",
                   "ACTIVE_REAR_COLLISION", "ACTIVE_LATERAL_COLLISION")
STOPPED_EGO, STOPPED_TRACK, ACTIVE_FRONT, ACTIVE_REAR, ACTIVE_LATERAL = range(5)


@dataclass
class CollisionResult:
    score: np.ndarray  # (N,) in {0, 0.5, 1}
    time_idx: np.ndarray  # (N,) step of the first at-fault collision, inf if none
    contacts: list[list[dict]]  # per proposal: the first contact with each object (debugging, golden events)


def first_per_group(keys: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each key, in the array's order."""
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


def no_at_fault_collisions(scene: ScoringScene, states: np.ndarray, corners: np.ndarray, areas: EgoAreas
                           ) -> CollisionResult:
    """states (N, T, 11), corners (N, T, 4, 2) FL, RL, RR, FR, areas with (N, T) flags."""
    objects = scene.objects
    n_prop, n_steps = states.shape[:2]
    n, t, a = box_contacts(scene, corners, np.arange(n_steps))

    kind = np.full(len(n), ACTIVE_LATERAL)
    open_ = np.hypot(states[n, t, C.VX], states[n, t, C.VY]) > C.STOPPED_TRACK_SPEED
    kind[~open_] = STOPPED_EGO
    stopped_track = open_ & objects.stopped[a]
    kind[stopped_track] = STOPPED_TRACK
    open_ &= ~stopped_track
    behind = open_ & (relative_angle(states[n, t, :3], objects.poses[a, t, :2]) > C.BEHIND_ANGLE)
    kind[behind] = ACTIVE_REAR
    open_ &= ~behind
    if open_.any():
        idx = np.flatnonzero(open_)
        front = segments_intersect_rects(corners[n[idx], t[idx]][:, [0, 3]], scene.object_corners[a[idx], t[idx]])
        kind[idx[front]] = ACTIVE_FRONT

    special = (areas.multiple_lanes | areas.non_drivable)[n, t]
    at_fault = (kind == STOPPED_TRACK) | (kind == ACTIVE_FRONT) | ((kind == ACTIVE_LATERAL) & special)

    key = n * max(len(objects), 1) + a
    excused_from = np.full(n_prop * max(len(objects), 1), np.inf)
    np.minimum.at(excused_from, key[~at_fault], t[~at_fault])
    counted = at_fault & (t < excused_from[key])

    score = np.ones(n_prop)
    np.minimum.at(score, n[counted], np.where(objects.is_agent[a[counted]], 0.0, C.NC_STATIC_OBJECT))
    time_idx = np.full(n_prop, np.inf)
    np.minimum.at(time_idx, n[counted], t[counted].astype(np.float64))

    contacts: list[list[dict]] = [[] for _ in range(n_prop)]
    for i in first_per_group(key):
        contacts[n[i]].append({
            "token": objects.tokens[a[i]], "time_idx": int(t[i]), "type": COLLISION_TYPES[kind[i]],
            "at_fault": bool(at_fault[i]), "object_type": AGENT_TYPES[objects.types[a[i]]],
            "ego_multiple_lanes_or_off_road": bool(special[i]),
        })
    return CollisionResult(score, time_idx, contacts)
