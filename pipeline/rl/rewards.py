"""PDMS rewards for RL rollouts, computed by a pool of Ray actors that each hold one scorer.

The trainer hands `RewardPool.score` a batch of (scene, candidates (N, 8, 3)); the batch is cut into chunks of
`rl.reward_chunk_scenes` scenes and each idle actor gets one chunk at a time. An actor that dies (or runs past
`rl.reward_timeout_s`) is killed, replaced by a fresh one, and its chunk goes back to the front of the queue; a
chunk's answer is taken only from the call in flight for it, so no reward is lost or counted twice. An
exception raised by the scorer itself is a bug in scoring, not a lost worker: it is not retried.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
from collections import deque
from collections.abc import Callable
from typing import Protocol

import numpy as np
import ray

from pipeline.config import Config, RLConfig
from pipeline.ray_runtime import connect
from pipeline.scene import FUTURE_STEPS, Sample

log = logging.getLogger(__name__)

Rewards = dict[str, np.ndarray]
# Losing the actor, or the node holding its answer, is retried; everything else is raised.
_LOST_WORKER_ERRORS = (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError)


class Scorer(Protocol):
    """What a reward actor holds. A scorer may also offer `score_batch(items) -> list[Rewards]` (same results as
    `score` item by item; pipeline.pdms.Scorer simulates a whole chunk at once with it): a chunk then goes
    through that in one call."""

    def score(self, sample: Sample, trajectories: np.ndarray) -> Rewards: ...


class RewardError(RuntimeError):
    pass


@dataclasses.dataclass
class RewardPoolStats:
    scenes: int = 0  # scenes scored
    calls: int = 0  # actor calls answered
    retries: int = 0  # chunks sent again after their worker died or hung
    replaced_workers: int = 0


@dataclasses.dataclass
class _Chunk:
    id: int  # unique over the pool's life: an answer must name the chunk it was asked for
    indices: tuple[int, ...]  # positions in the caller's batch
    attempts: int = 0


class _RewardWorker:
    """The actor: builds its scorer once, then scores chunks of scenes."""

    def __init__(self, scorer_factory: Callable[[], Scorer]):
        self._scorer = scorer_factory()

    def ready(self) -> int:
        return os.getpid()

    def score(self, chunk_id: int, items: list[tuple[Sample, np.ndarray]]) -> tuple[int, list[Rewards]]:
        if len(items) > 1 and hasattr(self._scorer, "score_batch"):
            return chunk_id, list(self._scorer.score_batch(items))
        return chunk_id, [self._scorer.score(sample, candidates) for sample, candidates in items]


def default_scorer_factory(cfg: Config) -> Callable[[], Scorer]:
    """`pipeline.pdms.Scorer(cfg.pdms)`, built inside each actor."""
    from pipeline.pdms import Scorer as PDMScorer

    return functools.partial(PDMScorer, cfg.pdms)


class RewardPool:
    """`rl.reward_workers` Ray actors scoring (scene, candidates) batches; results keep the batch's order."""

    def __init__(self, cfg: Config, scorer_factory: Callable[[], Scorer] | None = None):
        self._rl: RLConfig = cfg.rl
        self._factory = scorer_factory if scorer_factory is not None else default_scorer_factory(cfg)
        self._workers: list[ray.actor.ActorHandle] = []
        self._starting: set[int] = set()  # slots of replacement workers that have not answered yet
        self._next_chunk_id = 0
        self.stats = RewardPoolStats()
        self._owns_ray = connect(self._rl.ray_address)
        try:
            self._actor = ray.remote(_RewardWorker).options(
                num_cpus=self._rl.reward_worker_cpus, max_restarts=0, scheduling_strategy="SPREAD"
            )
            self._warn_if_short_of_cpus()
            self._workers = [self._actor.remote(self._factory) for _ in range(self._rl.reward_workers)]
            self._wait_ready()
        except BaseException:
            self.close()
            raise

    @property
    def num_workers(self) -> int:
        return len(self._workers)

    def score(self, batch: list[tuple[Sample, np.ndarray]]) -> list[Rewards]:
        """One dict of (N,) arrays per batch entry, in the batch's order."""
        if not self._workers:
            raise RewardError("RewardPool is closed")
        items = [_prepared(i, sample, candidates) for i, (sample, candidates) in enumerate(batch)]
        step = self._rl.reward_chunk_scenes
        pending = deque(self._new_chunk(range(i, min(i + step, len(items)))) for i in range(0, len(items), step))
        results: list[Rewards | None] = [None] * len(items)
        running: dict[ray.ObjectRef, tuple[int, _Chunk, float]] = {}  # call -> (worker slot, chunk, deadline)
        idle = deque(range(len(self._workers)))
        while pending or running:
            while pending and idle:
                slot, chunk = idle.popleft(), pending.popleft()
                call = self._workers[slot].score.remote(chunk.id, [items[i] for i in chunk.indices])
                running[call] = (slot, chunk, time.monotonic() + self._call_timeout_s(slot))
            wait_s = max(0.0, min(deadline for _, _, deadline in running.values()) - time.monotonic())
            done, _ = ray.wait(list(running), num_returns=1, timeout=wait_s)
            for call in done:
                slot, chunk, _ = running.pop(call)
                try:
                    chunk_id, answers = ray.get(call)
                except _LOST_WORKER_ERRORS as err:
                    self._lose_worker(slot, chunk, pending, f"died ({type(err).__name__})")
                except ray.exceptions.RayTaskError as err:
                    names = [items[i][0].key for i in chunk.indices]
                    raise RewardError(f"the scorer raised on scenes {names}: {err.cause!r}") from err
                else:
                    self._store(chunk, chunk_id, answers, items, results)
                    self._starting.discard(slot)
                idle.append(slot)
            now = time.monotonic()
            for call, (slot, chunk, deadline) in list(running.items()):
                if deadline <= now:
                    del running[call]
                    self._lose_worker(slot, chunk, pending, f"ran past its deadline ({self._call_timeout_s(slot)} s)")
                    idle.append(slot)
        missing = [i for i, r in enumerate(results) if r is None]
        if missing:
            raise RewardError(f"batch entries {missing} have no reward")
        self.stats.scenes += len(items)
        return results  # type: ignore[return-value]

    def close(self) -> None:
        if ray.is_initialized():
            for worker in self._workers:
                ray.kill(worker)
        self._workers = []
        if self._owns_ray:
            ray.shutdown()
            self._owns_ray = False

    def __enter__(self) -> RewardPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _new_chunk(self, indices: range) -> _Chunk:
        self._next_chunk_id += 1
        return _Chunk(self._next_chunk_id, tuple(indices))

    def _store(self, chunk: _Chunk, chunk_id: int, answers: list[Rewards], items, results: list) -> None:
        if chunk_id != chunk.id or len(answers) != len(chunk.indices):
            raise RewardError(f"chunk {chunk.id} ({len(chunk.indices)} scenes) was answered as chunk {chunk_id} "
                              f"with {len(answers)} results")
        for i, rewards in zip(chunk.indices, answers):
            if results[i] is not None:
                raise RewardError(f"batch entry {i} ({items[i][0].key}) was scored twice")
            results[i] = _checked_rewards(rewards, len(items[i][1]), items[i][0].key)
        self.stats.calls += 1

    def _lose_worker(self, slot: int, chunk: _Chunk, pending: deque, why: str) -> None:
        """Kill and replace the worker at `slot`; its chunk goes first in the queue unless out of retries."""
        ray.kill(self._workers[slot], no_restart=True)
        self._workers[slot] = self._actor.remote(self._factory)
        self._starting.add(slot)
        self.stats.replaced_workers += 1
        chunk.attempts += 1
        if chunk.attempts > self._rl.reward_max_retries:
            raise RewardError(f"reward worker {slot} {why} on chunk {chunk.id}; the chunk was lost "
                              f"{chunk.attempts} times (rl.reward_max_retries={self._rl.reward_max_retries})")
        log.warning("reward worker %d %s; replaced it, retrying chunk %d (attempt %d)", slot, why, chunk.id,
                    chunk.attempts + 1)
        self.stats.retries += 1
        pending.appendleft(chunk)

    def _call_timeout_s(self, slot: int) -> float:
        """rl.reward_timeout_s, plus rl.reward_start_timeout_s for a replacement worker's first call."""
        return self._rl.reward_timeout_s + (self._rl.reward_start_timeout_s if slot in self._starting else 0.0)

    def _wait_ready(self) -> None:
        try:
            ray.get([w.ready.remote() for w in self._workers], timeout=self._rl.reward_start_timeout_s)
        except ray.exceptions.GetTimeoutError:
            raise RewardError(
                f"{len(self._workers)} reward workers were not up after rl.reward_start_timeout_s="
                f"{self._rl.reward_start_timeout_s}: the cluster may lack {self._need_cpus()} CPUs "
                f"(rl.reward_workers x rl.reward_worker_cpus)"
            ) from None
        except ray.exceptions.RayActorError as err:
            raise RewardError(f"a reward worker failed to start (building its scorer): {err}") from err

    def _need_cpus(self) -> float:
        return self._rl.reward_workers * self._rl.reward_worker_cpus

    def _warn_if_short_of_cpus(self) -> None:
        have = ray.cluster_resources().get("CPU", 0.0)
        if have < self._need_cpus():
            log.warning("reward workers need %g CPUs and the Ray cluster has %g now: they start only if it grows",
                        self._need_cpus(), have)


def _prepared(index: int, sample: Sample, candidates: np.ndarray) -> tuple[Sample, np.ndarray]:
    """Validate one batch entry; the cameras stay behind (the scorer reads boxes and maps, not pixels)."""
    if not isinstance(sample, Sample):
        raise TypeError(f"batch entry {index}: expected (Sample, candidates), got {type(sample).__name__}")
    candidates = np.asarray(candidates)
    if candidates.ndim != 3 or candidates.shape[0] < 1 or candidates.shape[1:] != (FUTURE_STEPS, 3):
        raise ValueError(f"batch entry {index} ({sample.key}): candidates of shape {candidates.shape}, "
                         f"expected (N >= 1, {FUTURE_STEPS}, 3) ego-frame poses")
    if not np.isfinite(candidates).all():
        raise ValueError(f"batch entry {index} ({sample.key}): candidates hold NaN or inf")
    if sample.cameras is not None:
        sample = dataclasses.replace(sample, cameras=None)
    return sample, candidates


def _checked_rewards(rewards: Rewards, n: int, scene: str) -> Rewards:
    if not isinstance(rewards, dict):
        raise RewardError(f"scene {scene}: the scorer returned {type(rewards).__name__}, expected a dict of arrays")
    out = {}
    for name, values in rewards.items():
        values = np.asarray(values)
        if values.shape != (n,):
            raise RewardError(f"scene {scene}: scorer field '{name}' has shape {values.shape}, expected ({n},)")
        out[name] = values
    return out
