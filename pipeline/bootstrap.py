"""Confidence intervals for a mean over scenes that are not independent draws.

Test scenes come in clusters: one ego's frames in one log, 0.5 s or so apart, score alike. Resampling single
scenes would treat 20 frames of one merge as 20 pieces of evidence and give intervals too narrow; the
cluster (block) bootstrap resamples whole clusters with replacement and takes the scene-weighted mean of each
resample, so a cluster counts once however many frames it has. Percentile intervals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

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


def cluster_bootstrap_mean(values: Sequence[float], clusters: Sequence[str], resamples: int,
                           confidence: float = 0.95, seed: int = 0) -> Interval:
    """The mean of `values` and its percentile interval from `resamples` cluster-bootstrap resamples:
    each resample draws as many clusters as there are, with replacement, and averages all their scenes."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or len(x) != len(clusters) or len(x) == 0:
        raise ValueError(f"cluster_bootstrap_mean: expected as many values as cluster labels (>= 1), "
                         f"got {x.shape} values and {len(clusters)} labels")
    if resamples < 1:
        raise ValueError(f"resamples: expected >= 1, got {resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected in (0, 1), got {confidence}")
    _, index = np.unique(np.asarray(clusters, dtype=object).astype(str), return_inverse=True)
    n_clusters = int(index.max()) + 1
    sums = np.bincount(index, weights=x, minlength=n_clusters)
    counts = np.bincount(index, minlength=n_clusters).astype(np.float64)
    rng = np.random.default_rng(seed)
    weights = rng.multinomial(n_clusters, np.full(n_clusters, 1.0 / n_clusters), size=resamples)  # (R, G)
    means = (weights @ sums) / (weights @ counts)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return Interval(float(x.mean()), float(low), float(high), n_clusters)
