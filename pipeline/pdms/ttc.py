"""TTC, time to collision within bound (navsim_pdms.md §11).

At each step t = 0..40 the ego footprint is moved 0, 0.3, 0.6 and 0.9 s ahead at its current speed along
its current heading and compared with the objects at frame t + 0, 3, 6, 9. Hits are skipped while the ego
is slower than 5e-3 m/s. A hit is an infraction if the object's centre is ahead of the rear axle (< 30 deg),
or not behind it (<= 150 deg) while the ego straddles lanes, leaves the drivable area or has its rear axle
in an intersection. Any other hit puts the object on the proposal's TTC ignore list for good. Steps are
visited in time order, projections in order within a step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.pdms import constants as C
from pipeline.pdms.areas import EgoAreas
from pipeline.pdms.contacts import box_contacts
from pipeline.pdms.geometry import relative_angle
from pipeline.pdms.nc import first_per_group
from pipeline.pdms.scoring_scene import ScoringScene

_STEPS = np.array(C.TTC_PROJECTION_STEPS)


@dataclass
class TTCResult:
    score: np.ndarray  # (N,) in {0, 1}
    time_idx: np.ndarray  # (N,) ego step of the first infraction, inf if none
    hits: list[list[dict]]  # per proposal: the first hit with each object that was not skipped


def time_to_collision(scene: ScoringScene, states: np.ndarray, corners: np.ndarray, areas: EgoAreas
                      ) -> TTCResult:
    """states (N, T, 11), corners (N, T, 4, 2), areas with (N, T) flags."""
    objects = scene.objects
    n_prop, n_steps = states.shape[:2]
    speed = np.hypot(states[..., C.VX], states[..., C.VY])
    heading = states[..., C.HEADING]
    per_second = np.stack([np.cos(heading) * speed, np.sin(heading) * speed], axis=-1)  # (N, T, 2)
    shifts = per_second[:, :, None, None, :] * (_STEPS.astype(np.float64) * C.DT)[None, None, :, None, None]
    projected = (corners[:, :, None] + shifts).reshape(n_prop, n_steps * len(_STEPS), 4, 2)
    frames = (np.arange(n_steps)[:, None] + _STEPS[None]).reshape(-1)
    n, k, a = box_contacts(scene, projected, frames)
    t, j = k // len(_STEPS), k % len(_STEPS)

    live = speed[n, t] >= C.TTC_STOPPED_EGO_SPEED
    n, k, a, t, j = n[live], k[live], a[live], t[live], j[live]
    angle = relative_angle(states[n, t, :3], objects.poses[a, frames[k], :2])
    ahead = angle < C.AHEAD_ANGLE
    not_behind = ~(angle > C.BEHIND_ANGLE)
    lanes_or_off_road = (areas.multiple_lanes | areas.non_drivable)[n, t]
    intersection = areas.in_intersection[n, t]
    infraction = ahead | ((lanes_or_off_road | intersection) & not_behind)

    key = n * max(len(objects), 1) + a
    ignored_from = np.full(n_prop * max(len(objects), 1), np.iinfo(np.int64).max)
    np.minimum.at(ignored_from, key[~infraction], k[~infraction])
    counted = infraction & (k < ignored_from[key])

    score = np.ones(n_prop)
    score[n[counted]] = 0.0
    time_idx = np.full(n_prop, np.inf)
    np.minimum.at(time_idx, n[counted], t[counted].astype(np.float64))

    hits: list[list[dict]] = [[] for _ in range(n_prop)]
    for i in first_per_group(key):
        if ahead[i]:
            decision = "infraction_ahead"
        elif infraction[i]:
            decision = ("infraction_not_behind_in_multiple_lanes_or_off_road" if lanes_or_off_road[i]
                        else "infraction_not_behind_in_intersection")
        else:
            decision = "ignored"
        hits[n[i]].append({"token": objects.tokens[a[i]], "time_idx": int(t[i]),
                           "projection_s": round(float(_STEPS[j[i]] * C.DT), 1), "decision": decision})
    return TTCResult(score, time_idx, hits)
