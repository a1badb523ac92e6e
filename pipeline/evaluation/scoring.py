"""PDMS of planned candidates per scene, optionally next to the reference baselines, in this process or over
pdms.processes worker processes. One scorer call per scene scores every candidate, so the scene's PDM-Closed
rollout (the baselines' third plan and every plan's progress reference) is computed once."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from pipeline.config import PDMSConfig
from pipeline.evaluation.baselines import METRICS, baseline_plans
from pipeline.pdms import Scorer, ScoringPool
from pipeline.scene import Sample


def _score_with_baselines(scorer: Scorer, items: list[tuple[Sample, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """Per item, the BASELINES' plans then the item's candidates, in one scorer call (a ScoringPool function)."""
    return scorer.score_batch([(s, np.concatenate([baseline_plans(s, scorer), c])) for s, c in items])


def _score_only(scorer: Scorer, items: list[tuple[Sample, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    return scorer.score_batch(items)


class CandidateScoring:
    """PDMS of per-scene candidates, in this process or over pdms.processes worker processes."""

    def __init__(self, cfg: PDMSConfig):
        processes = cfg.processes
        self._pool = ScoringPool(processes, cfg) if processes > 1 else None
        self._scorer = Scorer(cfg)

    def score(self, samples: Sequence[Sample], candidates: np.ndarray, baselines: bool = False
              ) -> dict[str, np.ndarray]:
        """candidates (B, C, 8, 3) -> metric -> (B, C), or (B, 3 + C) with the BASELINES' plans first."""
        fn = _score_with_baselines if baselines else _score_only
        items = list(zip(samples, candidates))
        if self._pool is None:
            results = fn(self._scorer, items)
        else:
            results = self._pool.map_chunks(fn, [(replace(s, cameras=None), c) for s, c in items], 1)
        return {m: np.stack([r[m] for r in results]) for m in METRICS}

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()

    def __enter__(self) -> CandidateScoring:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

