"""Confidence intervals for a mean over scenes that are not independent draws.

Test scenes come in clusters: one ego's frames in one log, 0.5 s or so apart, score alike. Resampling single
scenes would treat 20 frames of one merge as 20 pieces of evidence and give intervals too narrow; the
cluster (block) bootstrap resamples whole clusters with replacement and takes the scene-weighted mean of each
resample, so a cluster counts once however many frames it has. Percentile intervals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Interval:
    mean: float  # the plain mean over scenes
    low: float
    high: float
    clusters: int

    def as_dict(self, scale: float = 1.0) -> dict[str, float]:
        return {"mean": scale * self.mean, "low": scale * self.low, "high": scale * self.high,
                "clusters": float(self.clusters)}


class ClusterBootstrap:
    """The resamples, drawn once for a set of scenes: each draws as many clusters as there are, with
    replacement. Every series of per-scene values scored against it shares the same resamples."""

    def __init__(self, clusters: Sequence[str], resamples: int, seed: int = 0):
        if len(clusters) == 0:
            raise ValueError("cluster_bootstrap_mean: expected as many values as cluster labels (>= 1), got none")
        if resamples < 1:
            raise ValueError(f"resamples: expected >= 1, got {resamples}")
        _, self._index = np.unique(np.asarray(clusters, dtype=object).astype(str), return_inverse=True)
        self.clusters = int(self._index.max()) + 1
        counts = np.bincount(self._index, minlength=self.clusters).astype(np.float64)
        rng = np.random.default_rng(seed)
        self._weights = rng.multinomial(self.clusters, np.full(self.clusters, 1.0 / self.clusters),
                                        size=resamples)  # (R, G): how often each resample draws each cluster
        self._scenes = self._weights @ counts  # (R,) scenes in each resample

    def mean(self, values: Sequence[float], confidence: float = 0.95) -> Interval:
        """The mean of `values` (one per scene) and its percentile interval over the resamples."""
        x = np.asarray(values, dtype=np.float64)
        if x.shape != self._index.shape:
            raise ValueError(f"cluster_bootstrap_mean: expected as many values as cluster labels (>= 1), "
                             f"got {x.shape} values and {len(self._index)} labels")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence: expected in (0, 1), got {confidence}")
        means = (self._weights @ np.bincount(self._index, weights=x, minlength=self.clusters)) / self._scenes
        tail = 100.0 * (1.0 - confidence) / 2.0
        low, high = np.percentile(means, [tail, 100.0 - tail])
        return Interval(float(x.mean()), float(low), float(high), self.clusters)


def cluster_bootstrap_mean(values: Sequence[float], clusters: Sequence[str], resamples: int,
                           confidence: float = 0.95, seed: int = 0) -> Interval:
    """The mean of `values` and its percentile interval from `resamples` cluster-bootstrap resamples."""
    return ClusterBootstrap(clusters, resamples, seed).mean(values, confidence)
