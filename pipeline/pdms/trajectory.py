"""Planned trajectories: ego-frame plans -> the 41 reference poses the tracker follows (navsim_pdms.md §3).

NAVSIM composes the plan with the initial rear-axle pose, stamps pose k at t0 + 0.5 (k + 1) s, prepends the
initial state, and samples the result at t0 + 0.1 j s (j = 0..40) by linear interpolation (heading unwrapped,
then wrapped to [-pi, pi)). Times pass through integer microseconds by truncation, both when the poses are
stamped and when they are sampled; we reproduce that, since with realistic time stamps it moves states by
up to ~5e-5 m. Only x, y and heading of the reference reach the tracker.
"""

from __future__ import annotations

import numpy as np

from pipeline.pdms.constants import DT, NUM_STATES, PLAN_INTERVAL_S
from pipeline.pdms.geometry import principal_value, relative_to_absolute
from pipeline.pdms.interpolation import linear_interpolate


def _to_us(seconds: np.ndarray) -> np.ndarray:
    """float seconds -> integer microseconds, truncating like `int(t * 1e6)`."""
    return np.trunc(np.asarray(seconds) * 1e6).astype(np.int64)


def plan_to_reference(plans: np.ndarray, ego_pose: np.ndarray, timestamp_us: int = 0,
                      interval_s: float = PLAN_INTERVAL_S) -> np.ndarray:
    """plans (N, P, 3) x, y, heading relative to the initial rear-axle pose, at interval_s, 2 * interval_s ...;
    ego_pose (3,) rear axle in the scoring frame -> (N, 41, 3) reference poses at t = 0, 0.1, ..., 4.0 s.

    A plan shorter than 4 s holds its last pose (NAVSIM clips the sample times to the trajectory's end).
    """
    plans = np.asarray(plans, np.float64)
    n, p, _ = plans.shape
    t0_s = timestamp_us * 1e-6
    offsets = np.arange(0.0, p * interval_s, interval_s)[:p] + interval_s
    knots_us = np.concatenate([[timestamp_us], _to_us(offsets + t0_s)]).astype(np.float64)

    absolute = relative_to_absolute(np.asarray(ego_pose, np.float64), plans)  # (N, P, 3)
    knots = np.concatenate([np.broadcast_to(np.asarray(ego_pose, np.float64), (n, 1, 3)), absolute], axis=1)
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)

    query_us = _to_us(np.arange(0.0, (NUM_STATES - 1) * DT + DT, DT) + t0_s)
    query_us = np.clip(query_us, knots_us[0], knots_us[-1]).astype(np.float64)

    poses = linear_interpolate(knots_us, np.moveaxis(knots, 1, 0), query_us)  # (41, N, 3)
    poses = np.moveaxis(poses, 0, 1)
    poses[..., 2] = principal_value(poses[..., 2])
    return poses


def constant_velocity_plan(speed: float, steps: int = 8, interval_s: float = PLAN_INTERVAL_S) -> np.ndarray:
    """NAVSIM's constant-velocity agent: straight ahead at the current speed, (steps, 3) in the ego frame."""
    x = (np.arange(steps) + 1) * interval_s * speed
    return np.stack([x, np.zeros(steps), np.zeros(steps)], axis=-1)
