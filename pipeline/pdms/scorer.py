"""NAVSIM v1.1 PDM Score of candidate trajectories: the evaluation metric and the RL reward.

`Scorer.score(sample, trajectories)` scores N ego-frame plans (N, 8, 3) of one scene. Each plan is
turned into 41 reference poses, tracked by the LQR + bicycle simulation and scored; its ego progress is
normalised in a pair with the scene's PDM-Closed rollout, as NAVSIM scores (PDM-Closed, agent) pairs. The
PDM-Closed rollout and everything else that depends on the scene only are computed once per scene and
kept (a bounded cache on the Scorer), so scoring several groups of one scene repeats none of it.

A Scorer holds its config and that cache, nothing global; it pickles to its config alone (a Ray reward
worker rebuilds the cache on its side). pipeline.pdms.parallel spreads many items over processes.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.config import PDMSConfig
from pipeline.pdms import constants as C
from pipeline.pdms.aggregate import paired_scores
from pipeline.pdms.comfort import ComfortFilters
from pipeline.pdms.geometry import absolute_to_relative
from pipeline.pdms.metrics import ProposalMetrics, evaluate
from pipeline.pdms.pdm_closed import pdm_closed_reference, starting_lane_speed_limit
from pipeline.pdms.sample_scene import sample_name, scene_from_sample
from pipeline.pdms.scoring_scene import ScoringScene
from pipeline.pdms.simulation import simulate
from pipeline.pdms.trajectory import plan_to_reference
from pipeline.scene import FUTURE_STEPS, Sample

SCORE_KEYS = ("nc", "dac", "ttc", "c", "ep", "ddc", "pdms", "progress_m")


@dataclass
class PreparedScene:
    """A scene with its progress reference already simulated and scored."""

    scene: ScoringScene
    reference_poses: np.ndarray  # (41, 3)
    reference_states: np.ndarray  # (1, 41, 11)
    reference_metrics: ProposalMetrics


def _fingerprint(sample: Sample) -> str:
    """A content hash of what scoring reads from a sample (its key alone could be reused by a source)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(sample_name(sample).encode())
    a = sample.agents

    def add(arr) -> None:
        arr = np.ascontiguousarray(arr)
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(arr.tobytes())

    for arr in (sample.ego_history, a.states, a.valid, a.types, a.size, sample.map.route):
        add(arr)
    h.update(repr((a.tokens, sample.map.route_lane_ids, sample.map.red_lights, sample.meta.get("ego"))).encode())
    for p in sample.map.polygons:
        h.update(f"{p.id}|{p.type}".encode())
        add(p.exterior)
    for lane in sample.map.lanes:  # centrelines and limits choose PDM-Closed's starting lane and speed
        h.update(f"{lane.id}|{lane.speed_limit}".encode())
        add(lane.centerline)
    return h.hexdigest()


class Scorer:
    def __init__(self, cfg: PDMSConfig | None = None):
        self.cfg = cfg if cfg is not None else PDMSConfig()
        self._filters = ComfortFilters()
        self._cache: OrderedDict[str, PreparedScene] = OrderedDict()

    def __getstate__(self) -> dict:
        return {"cfg": self.cfg}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["cfg"])

    # scene-level work, done once per scene -----------------------------------------------------------------

    def prepare_scene(self, scene: ScoringScene, reference_poses: np.ndarray) -> PreparedScene:
        """Simulate and score the progress reference, (41, 3) poses in the scene's frame."""
        reference_poses = np.asarray(reference_poses, np.float64).reshape(1, C.NUM_STATES, 3)
        states = simulate(reference_poses, scene.ego_state, scene.ego.wheel_base)
        return PreparedScene(scene, reference_poses[0], states, evaluate(scene, states, self._filters))

    def prepare(self, sample: Sample) -> PreparedScene:
        """The sample's scoring scene with PDM-Closed as the reference (cached)."""
        key = _fingerprint(sample)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        scene = scene_from_sample(sample)
        limit = starting_lane_speed_limit(sample.map, scene.ego_state[:3], scene.ego)
        prepared = self.prepare_scene(scene, pdm_closed_reference(scene, limit, self._filters))
        self._cache[key] = prepared
        while len(self._cache) > max(self.cfg.scene_cache_size, 1):
            self._cache.popitem(last=False)
        return prepared

    # candidates ------------------------------------------------------------------------------------------

    def score_prepared(self, prepared: PreparedScene, trajectories: np.ndarray) -> dict[str, np.ndarray]:
        """Frame-agnostic scoring: trajectories (N, P, 3) relative to the scene's initial rear-axle pose."""
        return self._score_batch([prepared], [np.asarray(trajectories, np.float64)])[0]

    def score(self, sample: Sample, trajectories: np.ndarray) -> dict[str, np.ndarray]:
        """trajectories (N, 8, 3) ego-frame x, y, heading at 0.5 ... 4.0 s -> SCORE_KEYS arrays of shape (N,)."""
        return self.score_batch([(sample, trajectories)])[0]

    def score_batch(self, items: Sequence[tuple[Sample, np.ndarray]]) -> list[dict[str, np.ndarray]]:
        """Several (sample, trajectories) items at once: one simulation for all their candidates, then each
        scene's metrics. Same results as `score` item by item, cheaper per item."""
        trajectories = [_checked(sample, t) for sample, t in items]
        return self._score_batch([self.prepare(sample) for sample, _ in items], trajectories)

    def _score_batch(self, prepared: list[PreparedScene], trajectories: list[np.ndarray]) -> list[dict]:
        sizes = [len(t) for t in trajectories]
        poses = [plan_to_reference(t, p.scene.ego_state[:3], p.scene.timestamp_us)
                 for p, t in zip(prepared, trajectories) if len(t)]
        if not poses:
            return [{k: np.zeros(0) for k in SCORE_KEYS} for _ in sizes]
        initial = np.concatenate([np.repeat(p.scene.ego_state[None], n, 0) for p, n in zip(prepared, sizes)])
        wheel_base = np.concatenate([np.full(n, p.scene.ego.wheel_base) for p, n in zip(prepared, sizes)])
        states = np.split(simulate(np.concatenate(poses), initial, wheel_base), np.cumsum(sizes)[:-1])
        return [self.score_states(p, s) for p, s in zip(prepared, states)]

    def score_states(self, prepared: PreparedScene, states: np.ndarray) -> dict[str, np.ndarray]:
        """SCORE_KEYS arrays (N,) for rollouts already simulated (or driven): states (N, 41, 11) in the scene's
        frame, each paired with the scene's reference for ego progress, as a plan's simulated rollout is."""
        if len(states) == 0:
            return {k: np.zeros(0) for k in SCORE_KEYS}
        m = evaluate(prepared.scene, states, self._filters)
        paired = paired_scores(prepared.reference_metrics, m)
        return {"nc": m.nc, "dac": m.dac, "ttc": m.ttc, "c": m.c, "ep": paired["ep"], "ddc": m.ddc,
                "pdms": paired["pdms"], "progress_m": m.progress_m}

    def pdm_closed_trajectory(self, sample: Sample) -> np.ndarray:
        """PDM-Closed as an ego-frame plan (8, 3) at 0.5 ... 4.0 s (from the cached reference)."""
        prepared = self.prepare(sample)
        steps = np.arange(1, FUTURE_STEPS + 1) * round(C.PLAN_INTERVAL_S / C.DT)
        return absolute_to_relative(prepared.scene.ego_state[:3], prepared.reference_poses[steps])


def _checked(sample: Sample, trajectories: np.ndarray) -> np.ndarray:
    trajectories = np.asarray(trajectories, np.float64)
    if trajectories.ndim != 3 or trajectories.shape[1:] != (FUTURE_STEPS, 3):
        raise ValueError(f"{sample_name(sample)}: trajectories must have shape (N, {FUTURE_STEPS}, 3), "
                         f"got {trajectories.shape}")
    if not np.all(np.isfinite(trajectories)):
        raise ValueError(f"{sample_name(sample)}: trajectories must be finite")
    return trajectories


def score(sample: Sample, trajectories: np.ndarray) -> dict[str, np.ndarray]:
    """One-off scoring with a fresh Scorer (keep a Scorer to reuse scene work across calls)."""
    return Scorer().score(sample, trajectories)
