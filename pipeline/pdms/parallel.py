"""Scoring many (sample, trajectories) items over processes.

Each worker process holds one Scorer for its lifetime (so its scene cache serves every chunk it gets);
items go out in contiguous chunks, so consecutive items of one scene mostly meet a warm cache. Camera
images are dropped before items are sent: the score does not read them.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from pipeline.config import PDMSConfig
from pipeline.pdms.scorer import Scorer
from pipeline.scene import Sample

Item = tuple[Sample, np.ndarray]
_worker_scorer: Scorer | None = None  # one per worker process, set by the pool's initializer


def _start_worker(cfg: PDMSConfig) -> None:
    global _worker_scorer
    _worker_scorer = Scorer(cfg)


def _score_items(scorer: Scorer, items: list[Item]) -> list[dict[str, np.ndarray]]:
    return scorer.score_batch(items)


def _run_chunk(fn: Callable[[Scorer, list], list], items: list) -> list:
    assert _worker_scorer is not None, "ScoringPool worker started without a Scorer"
    return fn(_worker_scorer, items)


class ScoringPool:
    """`processes` spawned workers, each with a Scorer(cfg); reuse one pool across calls to keep their caches."""

    def __init__(self, processes: int, cfg: PDMSConfig | None = None):
        if processes < 1:
            raise ValueError(f"pdms.processes: expected >= 1, got {processes}")
        self.processes = processes
        cfg = cfg if cfg is not None else PDMSConfig()
        self._pool = ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_start_worker, initargs=(cfg,))

    def score_many(self, items: Sequence[Item], chunks_per_process: int = 4) -> list[dict[str, np.ndarray]]:
        light = [(replace(sample, cameras=None), trajectories) for sample, trajectories in items]
        return self.map_chunks(_score_items, light, chunks_per_process)

    def map_chunks(self, fn: Callable[[Scorer, list], list], items: Sequence, chunks_per_process: int = 4) -> list:
        """`fn(scorer, chunk) -> list` over contiguous chunks of items in the workers, results in order. `fn`
        must be a module-level function (it is pickled); items should carry no camera images."""
        items = list(items)
        n_chunks = max(1, min(len(items), self.processes * chunks_per_process))
        bounds = np.linspace(0, len(items), n_chunks + 1).round().astype(int)
        jobs = [items[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
        return [r for chunk in self._pool.map(_run_chunk, [fn] * len(jobs), jobs) for r in chunk]

    def close(self) -> None:
        self._pool.shutdown()

    def __enter__(self) -> ScoringPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def score_many(items: Sequence[Item], cfg: PDMSConfig | None = None,
               processes: int | None = None) -> list[dict[str, np.ndarray]]:
    """Score items, in order, over `processes` (default cfg.processes) processes; 1 = in this process."""
    cfg = cfg if cfg is not None else PDMSConfig()
    processes = int(processes if processes is not None else cfg.processes)
    items = list(items)
    if processes <= 1 or len(items) <= 1:
        return Scorer(cfg).score_batch(items)
    with ScoringPool(min(processes, len(items)), cfg) as pool:
        return pool.score_many(items)
