"""The reference baselines' plans for a Sample, as (8, 3) ego-frame poses at 0.5 ... 4.0 s."""

from __future__ import annotations

import numpy as np

from pipeline.pdms.scorer import Scorer
from pipeline.pdms.trajectory import constant_velocity_plan
from pipeline.scene import FUTURE_STEPS, PLAN_DT, Sample


def constant_velocity_trajectory(sample: Sample) -> np.ndarray:
    """NAVSIM's ConstantVelocityAgent: straight ahead at the current speed |(vx, vy)|."""
    speed = float(np.hypot(*np.asarray(sample.ego_history[-1][3:5], np.float64)))
    return constant_velocity_plan(speed, FUTURE_STEPS, PLAN_DT)


def pdm_closed_trajectory(sample: Sample, scorer: Scorer | None = None) -> np.ndarray:
    """PDM-Closed's plan (pass the Scorer that will score the scene to reuse its cached rollout)."""
    return (scorer if scorer is not None else Scorer()).pdm_closed_trajectory(sample)
