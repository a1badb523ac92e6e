"""The inference-budget sweeps of the paper's Figures 6-7: single-trajectory PDMS against S_draft and K, and
best-of-N PDMS against N_g and the NMS radius."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np
import torch

from pipeline.config import Config
from pipeline.evaluation.baselines import METRICS
from pipeline.evaluation.evaluate import ScenePlanner, batched, pick
from pipeline.evaluation.scoring import CandidateScoring
from pipeline.model.planner import Planner
from pipeline.scene import Sample


def _mean_rows(sums: dict[tuple, dict[str, float]], counts: dict[tuple, int], keys: tuple[str, ...]) -> list[dict]:
    """Per sweep point: its settings, the mean of each value (x100 for the PDMS metrics), the scene count."""
    return [{**dict(zip(keys, k)), **{m: (100.0 if m in METRICS else 1.0) * v / counts[k]
                                      for m, v in sums[k].items()}, "samples": counts[k]} for k in sorted(sums)]


def _accumulate(sums: dict, counts: dict, key: tuple, values: dict[str, float]) -> None:
    acc = sums.setdefault(key, dict.fromkeys(values, 0.0))
    for m, v in values.items():
        acc[m] += float(v)
    counts[key] = counts.get(key, 0) + 1


def sweep_draft_edit(planner: Planner, samples: Iterable[Sample], cfg: Config, max_steps: int) -> list[dict]:
    """Single-trajectory PDMS for S_draft = 1 ... max_steps and K = 0 ... max_steps AutoEdit rounds. One decode
    per S_draft with K = max_steps serves every K: the rollout records the state after each round.
    `edited_tokens`: the mean count of positions where the plan after K rounds differs from its draft."""
    if max_steps < 1:
        raise ValueError(f"eval.sweep_steps: expected >= 1, got {max_steps}")
    runner = ScenePlanner(planner, cfg.eval.seed, cfg.decode.greedy)
    sums, counts = {}, {}
    grid = [(s, k) for s in range(1, max_steps + 1) for k in range(max_steps + 1)]
    with CandidateScoring(cfg.pdms) as scoring:
        for batch in batched(samples, cfg.eval.batch_size):
            cache = runner.encode(batch)
            states = []
            for s in range(1, max_steps + 1):
                plans = runner.plan(cache, dataclasses.replace(cfg.decode, n_goals=1, s_draft=s, k_edit=max_steps))
                states.append(plans.rollout.states[:, s:])  # (B, K + 1, 16): after drafting, after each round
            states = torch.stack(states, dim=1)  # (B, S_draft values, K + 1, 16)
            edited = (states != states[:, :, :1]).sum(-1).flatten(1).cpu()  # (B, len(grid)) vs each one's draft
            scores = scoring.score(batch, runner.poses(states.flatten(1, 2)))
            for i in range(len(batch)):
                for c, key in enumerate(grid):
                    _accumulate(sums, counts, key, {**pick(scores, i, c), "edited_tokens": float(edited[i, c])})
    return _mean_rows(sums, counts, ("s_draft", "k_edit"))


def sweep_goals(planner: Planner, samples: Iterable[Sample], cfg: Config, radii: Sequence[float],
                max_goals: int) -> list[dict]:
    """Best-of-N PDMS (oracle over the final plans) for N = 1 ... max_goals and each NMS radius. Goals come
    most confident first, so the best of the first N of a max_goals decode is the best-of-N decode (exactly so
    when greedy: greedy NMS keeps in confidence order). `goals_valid`: the mean count of NMS survivors."""
    if max_goals < 1 or not radii:
        raise ValueError(f"sweep_goals: expected max_goals >= 1 and radii, got {max_goals}, {list(radii)}")
    runner = ScenePlanner(planner, cfg.eval.seed, cfg.decode.greedy)
    sums, counts = {}, {}
    with CandidateScoring(cfg.pdms) as scoring:
        for batch in batched(samples, cfg.eval.batch_size):
            cache = runner.encode(batch)
            finals, valids = [], []
            for r in radii:
                plans = runner.plan(cache, dataclasses.replace(cfg.decode, n_goals=max_goals, nms_radius_m=float(r)))
                finals.append(plans.final_tokens[:, :, 0])
                valids.append(plans.goals.valid.cpu().numpy())
            scores = scoring.score(batch, runner.poses(torch.cat(finals, dim=1)))  # (B, len(radii) * max_goals)
            for i in range(len(batch)):
                for j, r in enumerate(radii):
                    pdms = np.where(valids[j][i], scores["pdms"][i, j * max_goals:(j + 1) * max_goals], -np.inf)
                    for n in range(1, max_goals + 1):
                        best = j * max_goals + int(np.argmax(pdms[:n]))
                        _accumulate(sums, counts, (float(r), n),
                                    {**pick(scores, i, best), "goals_valid": float(valids[j][i, :n].sum())})
    return _mean_rows(sums, counts, ("nms_radius_m", "n_goals"))
