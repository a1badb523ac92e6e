"""The objects the scorer collides the ego with: 10 Hz boxes over the observation frames.

`interpolate_track` is NAVSIM v1.1's metric-cache rule for turning 2 Hz ground truth into 10 Hz frames
(navsim_pdms.md §5.1). `Objects` holds every track of a scene in the scoring frame, plus what NAVSIM takes
from a track's *first appearance*: its class, its size and whether it counts as stopped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.pdms.constants import STOPPED_TRACK_SPEED
from pipeline.pdms.geometry import box_corners, normalize_angle
from pipeline.pdms.interpolation import linear_interpolate
from pipeline.scene import AGENT_TYPES, MOVING_AGENT_TYPES

_MOVING_TYPE = np.array([name in MOVING_AGENT_TYPES for name in AGENT_TYPES])


def interpolate_track(t: np.ndarray, states: np.ndarray, query_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample one track at query times.

    t (F,) strictly increasing seconds; states (F, 5) x, y, heading, vx, vy; query_t (T,).
    Returns states (T, 5) and valid (T,). The heading is unwrapped before the linear interpolation and
    wrapped to [-pi, pi] after it. A query is valid inside [t[0], t[-1]], both ends included, compared as
    given (NAVSIM queries `k * 0.1` for k = 0..50); invalid rows are zero. A track seen in exactly one
    frame is copied unchanged into every row, all valid.
    """
    t = np.asarray(t, np.float64)
    states = np.asarray(states, np.float64)
    query_t = np.asarray(query_t, np.float64)
    if t.ndim != 1 or len(t) == 0:
        raise ValueError(f"interpolate_track: t must be a non-empty 1-D array, got shape {t.shape}")
    if states.shape != (len(t), 5):
        raise ValueError(f"interpolate_track: states must have shape ({len(t)}, 5) (x, y, heading, vx, vy), "
                         f"got {states.shape}")
    if query_t.ndim != 1:
        raise ValueError(f"interpolate_track: query_t must be 1-D, got shape {query_t.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(states))):
        raise ValueError("interpolate_track: t and states must be finite")
    if np.any(np.diff(t) <= 0):
        raise ValueError(f"interpolate_track: t must be strictly increasing, got {t.tolist()}")

    if len(t) == 1:
        return np.repeat(states, len(query_t), axis=0), np.ones(len(query_t), bool)
    valid = (query_t >= t[0]) & (query_t <= t[-1])
    out = np.zeros((len(query_t), 5))
    if valid.any():
        values = states.copy()
        values[:, 2] = np.unwrap(values[:, 2])
        sampled = linear_interpolate(t, values, query_t[valid])
        sampled[:, 2] = normalize_angle(sampled[:, 2])
        out[valid] = sampled
    return out, valid


@dataclass
class Objects:
    """A scene's objects over F observation frames (frame k at t0 + 0.1 k s), in the scoring frame.

    stopped: NAVSIM's `is_track_stopped` on the first appearance: a static class, or a speed <= 0.05 m/s.
    ignored: objects the scorer never counts (PDM-Closed's own forecast drops what overlaps the ego at t0;
    the ground-truth observation of NAVSIM v1.1 ignores nothing).
    """

    tokens: list[str]
    types: np.ndarray  # (A,) int, index into pipeline.scene.AGENT_TYPES
    length: np.ndarray  # (A,)
    width: np.ndarray  # (A,)
    poses: np.ndarray  # (A, F, 3) box centre x, y, heading
    velocity: np.ndarray  # (A, F, 2) in the scoring frame
    valid: np.ndarray  # (A, F) bool
    stopped: np.ndarray  # (A,) bool
    ignored: np.ndarray  # (A,) bool

    @staticmethod
    def from_tracks(tokens: list[str], types: np.ndarray, length: np.ndarray, width: np.ndarray,
                    states: np.ndarray, valid: np.ndarray) -> Objects:
        """states (A, F, 5) x, y, heading, vx, vy; tracks never valid are dropped."""
        types = np.asarray(types, np.int64)
        valid = np.asarray(valid, bool)
        states = np.asarray(states, np.float64)
        if len(types) and (types.min() < 0 or types.max() >= len(AGENT_TYPES)):
            raise ValueError(f"object types must index AGENT_TYPES (0..{len(AGENT_TYPES) - 1}), got {types}")
        seen = valid.any(axis=1)
        keep = np.flatnonzero(seen)
        first = valid[keep].argmax(axis=1)
        first_speed = np.hypot(*states[keep, first, 3:5].T) if len(keep) else np.zeros(0)
        moving_type = _MOVING_TYPE[types[keep]]
        return Objects(
            tokens=[tokens[i] for i in keep],
            types=types[keep],
            length=np.asarray(length, np.float64)[keep],
            width=np.asarray(width, np.float64)[keep],
            poses=states[keep, :, :3],
            velocity=states[keep, :, 3:5],
            valid=valid[keep],
            stopped=~moving_type | (first_speed <= STOPPED_TRACK_SPEED),
            ignored=np.zeros(len(keep), bool),
        )

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def frames(self) -> int:
        return self.poses.shape[1]

    @property
    def is_agent(self) -> np.ndarray:
        """VEHICLE / PEDESTRIAN / BICYCLE: an at-fault collision gives NC 0 (static classes give 0.5)."""
        return _MOVING_TYPE[self.types]

    def corners(self) -> np.ndarray:
        """(A, F, 4, 2) box corners FL, RL, RR, FR (meaningless where not valid)."""
        return box_corners(self.poses[..., :2], self.poses[..., 2],
                           (self.length / 2)[:, None], (self.width / 2)[:, None])
