"""NAVSIM v1.1 PDM Score, rebuilt from its definition (../shared/reference/navsim_pdms.md) and batched.

Entry points: `score(sample, trajectories)`, `Scorer(cfg).score(...)`, `score_many(items)` / `ScoringPool`; the
reference baselines' plans `pdm_closed_trajectory(sample)` and `constant_velocity_trajectory(sample)`; and
`interpolate_track`, NAVSIM's 2 Hz -> 10 Hz ground-truth rule for the sources.
"""

from pipeline.pdms.baseline_plans import constant_velocity_trajectory, pdm_closed_trajectory
from pipeline.pdms.observation import interpolate_track
from pipeline.pdms.parallel import ScoringPool, score_many
from pipeline.pdms.scorer import SCORE_KEYS, Scorer, score

__all__ = ["SCORE_KEYS", "Scorer", "ScoringPool", "constant_velocity_trajectory", "interpolate_track",
           "pdm_closed_trajectory", "score", "score_many"]
