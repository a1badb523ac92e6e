"""The reference baselines of NAVSIM's tables, scored on a split: the logged human trajectory, constant
velocity and PDM-Closed. Per scene one scorer call scores all three, so PDM-Closed's rollout (which is both
the third plan and every plan's progress reference) is computed once. Metrics are means over scenes, x100,
each sub-metric averaged on its own, as NAVSIM reports them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace

import numpy as np

from pipeline.config import PDMSConfig
from pipeline.pdms import Scorer, ScoringPool, constant_velocity_trajectory
from pipeline.scene import Sample

METRICS = ("nc", "dac", "ttc", "c", "ep", "pdms")
METRIC_LABELS = {"nc": "NC", "dac": "DAC", "ttc": "TTC", "c": "C", "ep": "EP", "pdms": "PDMS"}
BASELINES = ("human", "constant_velocity", "pdm_closed")
BASELINE_LABELS = {"human": "Human log", "constant_velocity": "Constant velocity", "pdm_closed": "PDM-Closed"}


def baseline_plans(sample: Sample, scorer: Scorer) -> np.ndarray:
    """(3, 8, 3) ego-frame plans in BASELINES order; PDM-Closed comes from the scorer's cached rollout."""
    return np.stack([sample.expert.astype(np.float64), constant_velocity_trajectory(sample),
                     scorer.pdm_closed_trajectory(sample)])


def score_baselines(scorer: Scorer, samples: Sequence[Sample]) -> list[dict[str, dict[str, float]]]:
    """Per sample: method -> metric -> value. Usable as a ScoringPool.map_chunks function."""
    results = scorer.score_batch([(s, baseline_plans(s, scorer)) for s in samples])
    return [{method: {m: float(r[m][j]) for m in METRICS} for j, method in enumerate(BASELINES)} for r in results]


def summarise(per_sample: Sequence[dict[str, dict[str, float]]], methods: Iterable[str]) -> dict:
    """method -> metric -> mean x100, plus the sample count."""
    if not per_sample:
        raise ValueError("no samples were scored: the split is empty")
    out: dict = {method: {m: 100.0 * float(np.mean([row[method][m] for row in per_sample])) for m in METRICS}
                 for method in methods}
    out["samples"] = len(per_sample)
    return out


def evaluate_baselines(samples: Iterable[Sample], cfg: PDMSConfig, chunk: int = 32,
                       progress: Callable[[int], None] | None = None) -> dict:
    """Score the three baselines on every sample over cfg.processes processes (1 = this process)."""
    rows: list[dict] = []
    processes = cfg.processes
    pool = ScoringPool(processes, cfg) if processes > 1 else None
    scorer = Scorer(cfg)
    try:
        batch: list[Sample] = []

        def flush() -> None:
            rows.extend(pool.map_chunks(score_baselines, batch, 1) if pool else score_baselines(scorer, batch))
            if progress is not None:
                progress(len(batch))
            batch.clear()

        for sample in samples:
            batch.append(replace(sample, cameras=None))
            if len(batch) >= chunk * max(processes, 1):
                flush()
        if batch:
            flush()
    finally:
        if pool is not None:
            pool.close()
    return summarise(rows, BASELINES)


def markdown_table(summary: dict, labels: dict[str, str]) -> str:
    """A NAVSIM-style table: one row per method key in `labels`, in that order."""
    lines = ["| Method | " + " | ".join(METRIC_LABELS[m] for m in METRICS) + " |",
             "|---|" + "---:|" * len(METRICS)]
    for key, name in labels.items():
        lines.append(f"| {name} | " + " | ".join(f"{summary[key][m]:.1f}" for m in METRICS) + " |")
    return "\n".join(lines) + "\n"
