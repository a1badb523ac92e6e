"""Traffic windows of a CommonRoad folder: the files that record the same traffic at overlapping times.

NGSIM's CommonRoad files cut each recording into windows, and windows overlap: USA_Peach-4_2_T-1 carries the
vehicles of USA_Peach-4_1_T-1 2.0 s later, its lanelet network re-centred (every point moved by one
translation). Some files carry exactly the traffic of another and differ only in the planning problem. Either
way, the same vehicle at the same moment must not become two samples, nor land in both splits.

Two files are compared when they share lanelet ids whose first points all differ by one translation (the same
map, re-centred). They overlap when a vehicle with the same id, moved into the same frame, passes through the
same positions (within MATCH_M) at one constant step offset while it travels at least MATCH_TRAVEL_M: a
standing vehicle matches any offset and proves nothing, and NGSIM reuses vehicle ids across its recording
periods, but not their paths. Overlapping files are chained into one window (connected components); each file
gets its clock offset on the window's clock (file step k = window step offset + k, the earliest file at 0).
docs/data.md names examples of the windows this finds in the NGSIM folder.
"""

from __future__ import annotations

import itertools
from collections import Counter, defaultdict
from dataclasses import dataclass

import numpy as np

from data_prep.commonroad_xml import XmlObstacle, XmlTraffic

MATCH_M = 0.02  # positions of one vehicle in two files agree to the file's rounding
MATCH_TRAVEL_M = 5.0  # ... over at least this much travel
SAME_MAP_M = 1e-3  # lanelet anchors of one map, re-centred, differ by one translation to this tolerance


@dataclass(frozen=True)
class WindowFile:
    path: str
    offset: int  # steps: this file's step k is the window's step offset + k
    duplicate: bool  # its traffic is exactly an earlier file's (same signature): nothing new to read


def traffic_windows(traffic: list[XmlTraffic]) -> list[list[WindowFile]]:
    """Group the files of one location (already read, in the caller's order) into windows; each window
    lists its files in that order."""
    n = len(traffic)
    links: dict[int, list[tuple[int, int]]] = defaultdict(list)  # i -> [(j, offset_j - offset_i)]
    for i, j in itertools.combinations(range(n), 2):
        shift = clock_shift(traffic[i], traffic[j])
        if shift is not None:
            links[i].append((j, shift))
            links[j].append((i, -shift))
    seen: set[int] = set()
    windows = []
    for start in range(n):
        if start in seen:
            continue
        offsets = {start: 0}
        stack = [start]
        while stack:
            i = stack.pop()
            for j, shift in links[i]:
                if j not in offsets:
                    offsets[j] = offsets[i] + shift
                    stack.append(j)
        seen |= offsets.keys()
        low = min(offsets.values())
        signatures: set[str] = set()
        files = []
        for i in sorted(offsets):
            files.append(WindowFile(traffic[i].path, offsets[i] - low, traffic[i].signature in signatures))
            signatures.add(traffic[i].signature)
        windows.append(files)
    return windows


def clock_shift(a: XmlTraffic, b: XmlTraffic) -> int | None:
    """offset_b - offset_a in steps if the two files record overlapping traffic of one map, else None."""
    translation = _map_translation(a, b)
    if translation is None:
        return None
    moved = {o.id: o for o in b.obstacles}
    votes: Counter[int] = Counter()
    for oa in a.obstacles:
        ob = moved.get(oa.id)
        if ob is not None:
            shift = _vehicle_shift(oa, ob.xy + translation, ob.steps)
            if shift is not None:
                votes[shift] += 1
    return votes.most_common(1)[0][0] if votes else None


def _map_translation(a: XmlTraffic, b: XmlTraffic) -> np.ndarray | None:
    """t with (a point of b's map) + t = the same point in a's map, or None if the maps are not one."""
    common = sorted(a.anchors.keys() & b.anchors.keys())
    if not common:
        return None
    d = np.array([a.anchors[i] - b.anchors[i] for i in common])
    return d[0] if np.all(np.abs(d - d[0]) <= SAME_MAP_M) else None


def _vehicle_shift(oa: XmlObstacle, xy_b: np.ndarray, steps_b: np.ndarray) -> int | None:
    """s with a's position at step k + s == b's at step k over their common steps (and MATCH_TRAVEL_M of
    travel there), or None. Candidates for s: where a few of one track's positions lie on the other track."""
    for xy_ref, steps_ref, xy_other, steps_other, sign in ((oa.xy, oa.steps, xy_b, steps_b, 1),
                                                            (xy_b, steps_b, oa.xy, oa.steps, -1)):
        for anchor in sorted({0, len(xy_other) // 2, len(xy_other) - 1}):
            s = _candidate(xy_ref, steps_ref, xy_other[anchor], steps_other[anchor])
            if s is not None and _agrees(xy_ref, steps_ref, xy_other, steps_other, s):
                # ref = a: a's step k + s == b's step k, i.e. offset_b - offset_a = s; ref = b: the reverse.
                return s if sign == 1 else -s
    return None


def _candidate(xy: np.ndarray, steps: np.ndarray, point: np.ndarray, step: int) -> int | None:
    d = np.linalg.norm(xy - point, axis=1)
    k = int(np.argmin(d))
    return int(steps[k] - step) if d[k] <= MATCH_M else None


def _agrees(xy_ref: np.ndarray, steps_ref: np.ndarray, xy_other: np.ndarray, steps_other: np.ndarray, s: int) -> bool:
    """The two tracks coincide over their common steps (ref's step = other's step + s), with enough travel."""
    _, i_ref, i_other = np.intersect1d(steps_ref, steps_other + s, return_indices=True)
    if len(i_ref) < 2 or np.max(np.linalg.norm(xy_ref[i_ref] - xy_other[i_other], axis=1)) > MATCH_M:
        return False
    return bool(np.sum(np.linalg.norm(np.diff(xy_ref[i_ref], axis=0), axis=1)) >= MATCH_TRAVEL_M)
