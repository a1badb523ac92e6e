"""RewardPool: Ray actors score (scene, candidates) batches in order, equal to serial scoring, and survive
workers that die or hang mid-batch without losing or double-counting a reward.

The scorers here are cheap deterministic stand-ins for the PDM scorer, so the tests check the pool, not PDMS.
"""

from __future__ import annotations

import functools
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import ray
import ray.cloudpickle

from pipeline.config import load_config
from pipeline.ray_runtime import isolated_ray_env
from pipeline.rl.rewards import RewardError, RewardPool
from pipeline.scene import Agents, MapData, Sample

# Actors unpickle these scorers; the tests folder is not on their sys.path, so ship the classes by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


def make_sample(i: int, cameras: bool = False) -> Sample:
    t = np.arange(1, 9) * 0.5
    speed = 5.0 + i
    expert = np.stack([speed * t, 0.1 * i * t, np.zeros(8)], axis=1).astype(np.float32)
    return Sample(
        ego_history=np.zeros((4, 7), np.float32),
        command=1,
        instruction="go straight",
        expert=expert,
        agents=Agents.empty(),
        map=MapData(polygons=[], lanes=[], route=np.zeros((0, 2), np.float32), route_lane_ids=[]),
        cameras=np.zeros((2, 3, 8, 16, 3), np.uint8) if cameras else None,
        meta={"source": "test", "log": f"log{i}", "ego_id": "ego", "t0": float(i)},
    )


def make_batch(n_scenes: int, seed: int = 0) -> list[tuple[Sample, np.ndarray]]:
    rng = np.random.default_rng(seed)
    batch = []
    for i in range(n_scenes):
        sample = make_sample(i, cameras=i % 2 == 0)
        n = 1 + i % 6
        batch.append((sample, sample.expert[None] + rng.normal(0, 1.0, (n, 8, 3)).astype(np.float32)))
    return batch


def toy_pdms(sample: Sample, trajectories: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.linalg.norm(trajectories[:, -1, :2] - sample.expert[-1, :2], axis=-1))


class ToyScorer:
    """Deterministic reward plus where and how it was computed."""

    def __init__(self, log_path: str | None = None):
        self.log_path = log_path

    def score(self, sample: Sample, trajectories: np.ndarray) -> dict[str, np.ndarray]:
        n = len(trajectories)
        out = {"pdms": toy_pdms(sample, trajectories), "pid": np.full(n, os.getpid()),
               "cameras_sent": np.full(n, sample.cameras is not None)}
        if self.log_path:  # one line per scoring, appended atomically (O_APPEND, one short write)
            with open(self.log_path, "a") as f:
                f.write(sample.key + "\n")
        return out


class BatchingScorer(ToyScorer):
    def score_batch(self, items):
        return [{**self.score(s, t), "batched": np.full(len(t), True)} for s, t in items]


class DiesOnce(ToyScorer):
    """Scores, then the first call anywhere (claimed through a marker file) kills its own actor before answering."""

    def __init__(self, marker: str, how: str, log_path: str):
        super().__init__(log_path)
        self.marker, self.how = marker, how

    def score(self, sample, trajectories):
        out = super().score(sample, trajectories)
        if _claim(self.marker):
            if self.how == "exit":
                os._exit(1)
            ray.kill(ray.get_runtime_context().current_actor)
            time.sleep(60)
        return out


class HangsOnce(ToyScorer):
    def __init__(self, marker: str):
        super().__init__()
        self.marker = marker

    def score(self, sample, trajectories):
        if _claim(self.marker):
            time.sleep(3600)
        return super().score(sample, trajectories)


class AlwaysDies(ToyScorer):
    def score(self, sample, trajectories):
        os._exit(1)


class Raises(ToyScorer):
    def score(self, sample, trajectories):
        raise ValueError("no drivable area in this map")


class WrongLength(ToyScorer):
    def score(self, sample, trajectories):
        return {"pdms": np.zeros(len(trajectories) + 1)}


def broken_factory():
    raise RuntimeError("cannot build the scorer")


def _claim(marker: str) -> bool:
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        return True
    except FileExistsError:
        return False


def rl_cfg(**rl):
    return load_config([f"rl.{k}={v}" for k, v in rl.items()])


def assert_equal_to_serial(batch, results):
    assert len(results) == len(batch)
    for (sample, candidates), rewards in zip(batch, results):
        np.testing.assert_array_equal(rewards["pdms"], toy_pdms(sample, candidates))


def test_rewards_keep_order_equal_serial_scoring_and_spread_over_workers(local_ray):
    batch = make_batch(7)
    with RewardPool(rl_cfg(reward_workers=2, reward_chunk_scenes=2), ToyScorer) as pool:
        assert pool.num_workers == 2
        results = pool.score(batch)
        assert_equal_to_serial(batch, results)
        assert len({int(r["pid"][0]) for r in results}) == 2  # the first two chunks go to different actors
        assert not any(r["cameras_sent"].any() for r in results)
        assert (pool.stats.scenes, pool.stats.calls, pool.stats.retries) == (7, 4, 0)  # ceil(7 / 2) chunks
        assert pool.score([]) == []
    assert ray.is_initialized()  # the pool did not start Ray here, so it leaves it running


def test_chunks_of_several_scenes_go_through_score_batch_when_the_scorer_has_it(local_ray):
    batch = make_batch(4)
    with RewardPool(rl_cfg(reward_workers=2, reward_chunk_scenes=3), BatchingScorer) as pool:
        results = pool.score(batch)
    assert_equal_to_serial(batch, results)
    assert [bool(r.get("batched", [False])[0]) for r in results] == [True, True, True, False]  # chunks: 3 + 1


def test_default_workers_hold_the_pdm_scorer_and_match_it_in_process(local_ray):
    from pipeline.pdms import SCORE_KEYS, Scorer
    from pipeline.pdms.synthetic import busy_road

    rng = np.random.default_rng(1)
    scenes = [busy_road(seed) for seed in range(3)]
    batch = [(s, s.expert[None] + rng.normal(0, [0.5, 0.3, 0.02], (6, 8, 3)).cumsum(1)) for s in scenes]
    with RewardPool(rl_cfg(reward_workers=2, reward_chunk_scenes=2)) as pool:
        results = pool.score(batch)
    reference = Scorer()
    for (sample, candidates), rewards in zip(batch, results):
        expected = reference.score(sample, candidates)
        assert set(rewards) == set(SCORE_KEYS)
        for key in SCORE_KEYS:
            np.testing.assert_allclose(rewards[key], expected[key], rtol=1e-12, atol=1e-12, err_msg=key)
    assert len({tuple(r["pdms"]) for r in results}) == 3  # three different scenes, three different answers


@pytest.mark.parametrize("how", ["exit", "ray_kill"])
def test_worker_killed_mid_batch_is_replaced_and_only_its_scene_rescored(local_ray, tmp_path, how):
    batch = make_batch(6)
    log = tmp_path / "scored.log"
    factory = functools.partial(DiesOnce, str(tmp_path / "died"), how, str(log))
    with RewardPool(rl_cfg(reward_workers=2, reward_chunk_scenes=1), factory) as pool:
        results = pool.score(batch)
        assert (pool.stats.retries, pool.stats.replaced_workers, pool.stats.scenes) == (1, 1, 6)
    assert_equal_to_serial(batch, results)
    counts = Counter(log.read_text().split())
    # The dead actor had scored one scene without answering; only that scene was computed again.
    assert sorted(counts.values()) == [1, 1, 1, 1, 1, 2]
    assert set(counts) == {s.key for s, _ in batch}


def test_hung_worker_is_killed_after_the_timeout_and_its_chunk_retried(local_ray, tmp_path):
    batch = make_batch(4)
    factory = functools.partial(HangsOnce, str(tmp_path / "hung"))
    with RewardPool(rl_cfg(reward_workers=2, reward_timeout_s=4.0), factory) as pool:
        results = pool.score(batch)
        assert (pool.stats.retries, pool.stats.replaced_workers) == (1, 1)
    assert_equal_to_serial(batch, results)


def test_chunk_lost_more_than_max_retries_fails_the_batch(local_ray):
    with RewardPool(rl_cfg(reward_workers=1, reward_max_retries=1), AlwaysDies) as pool:
        with pytest.raises(RewardError, match=r"lost 2 times \(rl.reward_max_retries=1\)"):
            pool.score(make_batch(1))
        assert (pool.stats.retries, pool.stats.replaced_workers) == (1, 2)


def test_scorer_exception_is_raised_with_the_scene_and_not_retried(local_ray):
    batch = make_batch(2)
    with RewardPool(rl_cfg(reward_workers=1, reward_chunk_scenes=2), Raises) as pool:
        with pytest.raises(RewardError, match=r"test\|log0\|ego\|0\.00.*no drivable area"):
            pool.score(batch)
        assert pool.stats.retries == 0


def test_bad_input_and_bad_answers_are_rejected(local_ray):
    sample = make_sample(0)
    with RewardPool(rl_cfg(reward_workers=1), WrongLength) as pool:
        with pytest.raises(RewardError, match=r"'pdms' has shape \(4,\), expected \(3,\)"):
            pool.score([(sample, np.zeros((3, 8, 3)))])
        with pytest.raises(ValueError, match=r"batch entry 1 \(test\|log0.*shape \(3, 8, 2\)"):
            pool.score([(sample, np.zeros((3, 8, 3))), (sample, np.zeros((3, 8, 2)))])
        with pytest.raises(ValueError, match="NaN"):
            pool.score([(sample, np.full((1, 8, 3), np.nan))])
        with pytest.raises(TypeError, match="batch entry 0"):
            pool.score([({"not": "a sample"}, np.zeros((1, 8, 3)))])
    with pytest.raises(RewardError, match="closed"):
        pool.score([(sample, np.zeros((1, 8, 3)))])


def test_scorer_that_cannot_be_built_fails_the_pool_at_start(local_ray):
    with pytest.raises(RewardError, match="(?s)failed to start.*cannot build the scorer"):
        RewardPool(rl_cfg(reward_workers=1), broken_factory)


@pytest.mark.parametrize("override, field", [("reward_workers=0", "rl.reward_workers"),
                                             ("reward_chunk_scenes=0", "rl.reward_chunk_scenes"),
                                             ("reward_max_retries=-1", "rl.reward_max_retries")])
def test_bad_settings_are_rejected_before_ray_starts(override, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        RewardPool(load_config([f"rl.{override}"]), ToyScorer)


def test_isolated_env_keeps_a_reusable_token(tmp_path):
    env = isolated_ray_env(tmp_path / "r")
    token = Path(env["RAY_AUTH_TOKEN_PATH"])
    first = token.read_text()
    assert len(first.strip()) == 64 and token.stat().st_mode & 0o777 == 0o600
    assert isolated_ray_env(tmp_path / "r") == env and token.read_text() == first
    assert env["RAY_TMPDIR"] == str((tmp_path / "r").resolve())
