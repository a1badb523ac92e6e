"""PDMS evaluation of decoded plans on a split: the planner's draft, its post-AutoEdit plan and best-of-N, next to
the reference baselines (the human log, constant velocity, PDM-Closed) scored the same way on the same samples;
and the inference-budget sweeps of the paper's Figures 6-7.

Per scene, one PDM-scorer call scores every candidate (the baselines, the N_g drafts and the N_g final plans),
so the scene's PDM-Closed rollout is computed once. Single-trajectory rows use goal 0 (the most confident goal
after NMS); best-of-N is the oracle over the N final plans of valid goals. Metrics are means over scenes, x100
like the paper's tables.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np
import torch
from omegaconf import OmegaConf

from pipeline.config import Config, DecodeConfig
from pipeline.decode.plan import Plans, plan_cached
from pipeline.model.inputs import inputs_from_samples
from pipeline.model.planner import Planner
from pipeline.pdms import Scorer, constant_velocity_trajectory
from pipeline.scene import Sample

METRICS = ("nc", "dac", "ttc", "c", "ep", "pdms")
METRIC_LABELS = {"nc": "NC", "dac": "DAC", "ttc": "TTC", "c": "C", "ep": "EP", "pdms": "PDMS"}
BASELINES = ("human", "constant_velocity", "pdm_closed")
SWEEPS = ("none", "draft_edit", "goals", "all")


def method_labels(label: str, best_of: int) -> dict[str, str]:
    """Row key -> the table's row name; `label` names the checkpoint's training regime (SFT, RL, ...)."""
    return {"human": "Human log", "constant_velocity": "Constant velocity", "pdm_closed": "PDM-Closed",
            "draft": f"{label} draft", "autoedit": f"{label} + AutoEdit",
            f"best_of_{best_of}": f"{label} + AutoEdit, best-of-{best_of} (oracle)"}


def decode_config(base: DecodeConfig, **changes) -> DecodeConfig:
    """A copy of a decode config (a dataclass or a read-only OmegaConf node) with some fields changed."""
    values = OmegaConf.to_container(base) if OmegaConf.is_config(base) else dataclasses.asdict(base)
    return DecodeConfig(**{**values, **changes})


def batched(items: Iterable[Sample], size: int) -> Iterator[list[Sample]]:
    it = iter(items)
    while chunk := list(itertools.islice(it, size)):
        yield chunk


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class ScenePlanner:
    """Plans batches of Samples with one model: prompt inputs built and moved to the model's device, the prompt
    encoded once per batch and shared by every decode config asked of it."""

    def __init__(self, planner: Planner, seed: int, greedy: bool):
        self.planner = planner
        self.device = next(planner.parameters()).device
        self.generator = None if greedy else torch.Generator(self.device).manual_seed(seed)

    def encode(self, samples: Sequence[Sample]):
        inputs = inputs_from_samples(samples, self.planner.spec).to(self.device)
        with torch.no_grad():
            return self.planner.encode_prompt(inputs)

    def plan(self, cache, cfg: DecodeConfig) -> Plans:
        return plan_cached(self.planner, cache, cfg, generator=self.generator)

    def poses(self, tokens: torch.Tensor) -> np.ndarray:
        return self.planner.tokenizer.to_poses(tokens).double().cpu().numpy()


def score_candidates(scorer: Scorer, samples: Sequence[Sample], candidates: np.ndarray) -> dict[str, np.ndarray]:
    """candidates (B, C, 8, 3) -> metric -> (B, C), one scorer call for the batch."""
    results = scorer.score_batch(list(zip(samples, candidates)))
    return {m: np.stack([r[m] for r in results]) for m in METRICS}


# --- the main evaluation -----------------------------------------------------------------------------------


@dataclass
class FigureScene:
    """What a qualitative figure draws for one scene (cameras dropped)."""

    sample: Sample
    goals_xy: np.ndarray  # (G, 2)
    valid: np.ndarray  # (G,) bool
    drafts: np.ndarray  # (G, 8, 3)
    finals: np.ndarray  # (G, 8, 3)
    pdms_draft: np.ndarray  # (G,)
    pdms_final: np.ndarray  # (G,)


class _TopScenes:
    """The n scenes with the highest criterion, first seen first among equals."""

    def __init__(self, n: int):
        self.n, self._heap, self._count = n, [], itertools.count()

    def offer(self, criterion: float, make: Callable[[], FigureScene]) -> None:
        if self.n <= 0:
            return
        entry = (criterion, -next(self._count))
        if len(self._heap) < self.n:
            heapq.heappush(self._heap, (*entry, make()))
        elif entry > self._heap[0][:2]:
            heapq.heapreplace(self._heap, (*entry, make()))

    def scenes(self) -> list[FigureScene]:
        return [s for *_, s in sorted(self._heap, key=lambda e: e[:2], reverse=True)]


@dataclass
class Evaluation:
    best_of: int
    keys: list[str] = field(default_factory=list)
    scores: dict[str, dict[str, list[float]]] = field(default_factory=dict)  # method -> metric -> per scene
    goals_valid: list[int] = field(default_factory=list)  # per scene: goals that survived NMS
    edited_tokens: list[int] = field(default_factory=list)  # per scene: goal-0 tokens AutoEdit changed
    goal_figures: list[FigureScene] = field(default_factory=list)  # the largest spread of PDMS over goals
    edit_figures: list[FigureScene] = field(default_factory=list)  # the largest PDMS change by AutoEdit

    @property
    def methods(self) -> tuple[str, ...]:
        return (*BASELINES, "draft", "autoedit", f"best_of_{self.best_of}")

    def add(self, method: str, metrics: dict[str, float]) -> None:
        per = self.scores.setdefault(method, {m: [] for m in METRICS})
        for m in METRICS:
            per[m].append(float(metrics[m]))

    def summary(self) -> dict:
        """Means x100 per method, plus counts: the metrics JSON."""
        if not self.keys:
            raise ValueError("evaluation: no test samples were evaluated")
        out = {method: {m: 100.0 * float(np.mean(self.scores[method][m])) for m in METRICS}
               for method in self.methods}
        out["samples"] = len(self.keys)
        out["goals_valid_mean"] = float(np.mean(self.goals_valid))
        out["autoedit_changed_scenes"] = float(np.mean(np.asarray(self.edited_tokens) > 0))
        out["autoedit_tokens_mean"] = float(np.mean(self.edited_tokens))
        return out


def evaluate(planner: Planner, samples: Iterable[Sample], cfg: Config,
             progress: Callable[[int], None] | None = None) -> Evaluation:
    """Plan every sample with cfg.decode at N_g = cfg.eval.best_of goals and score it next to the baselines."""
    ev, n_goals = cfg.eval, int(cfg.eval.best_of)
    if n_goals < 1:
        raise ValueError(f"eval.best_of: expected >= 1, got {n_goals}")
    _check_batch(cfg)
    decode = decode_config(cfg.decode, n_goals=n_goals)
    runner, scorer = ScenePlanner(planner, int(ev.seed), bool(decode.greedy)), Scorer(cfg.pdms)
    result = Evaluation(best_of=n_goals)
    goal_top, edit_top = _TopScenes(int(ev.figures)), _TopScenes(int(ev.figures))
    for batch in batched(samples, int(ev.batch_size)):
        plans = runner.plan(runner.encode(batch), decode)
        drafted, final = plans.drafted_tokens[:, :, 0], plans.final_tokens[:, :, 0]  # (B, G, 16)
        drafts, finals = runner.poses(drafted), runner.poses(final)
        valid = plans.goals.valid.cpu().numpy()
        goals_xy = plans.goals.xy.cpu().numpy()
        edited = (drafted[:, 0] != final[:, 0]).sum(-1).cpu().numpy()
        baselines = np.stack([np.stack([s.expert.astype(np.float64), constant_velocity_trajectory(s),
                                        scorer.pdm_closed_trajectory(s)]) for s in batch])
        scores = score_candidates(scorer, batch, np.concatenate([baselines, drafts, finals], axis=1))
        nb, g = len(BASELINES), n_goals
        for i, sample in enumerate(batch):
            row = {m: scores[m][i] for m in METRICS}
            for j, name in enumerate(BASELINES):
                result.add(name, {m: row[m][j] for m in METRICS})
            result.add("draft", {m: row[m][nb] for m in METRICS})
            result.add("autoedit", {m: row[m][nb + g] for m in METRICS})
            final_pdms = np.where(valid[i], row["pdms"][nb + g:], -np.inf)
            best = nb + g + int(np.argmax(final_pdms))
            result.add(f"best_of_{g}", {m: row[m][best] for m in METRICS})
            result.keys.append(sample.key)
            result.goals_valid.append(int(valid[i].sum()))
            result.edited_tokens.append(int(edited[i]))
            pdms_draft, pdms_final = row["pdms"][nb:nb + g], row["pdms"][nb + g:]

            def figure(i=i, sample=sample, pdms_draft=pdms_draft, pdms_final=pdms_final) -> FigureScene:
                return FigureScene(replace(sample, cameras=None), goals_xy[i], valid[i], drafts[i], finals[i],
                                   pdms_draft, pdms_final)

            spread = float(np.ptp(pdms_final[valid[i]])) if valid[i].sum() > 1 else 0.0
            goal_top.offer(spread + 1e-3 * int(valid[i].sum()), figure)
            change = float(np.abs(pdms_final - pdms_draft)[valid[i]].sum())
            moved = float(np.abs(finals[i] - drafts[i])[valid[i], :, :2].sum())
            edit_top.offer(change + 1e-6 * moved, figure)
        if progress is not None:
            progress(len(batch))
    result.goal_figures, result.edit_figures = goal_top.scenes(), edit_top.scenes()
    return result


def _check_batch(cfg: Config) -> None:
    if cfg.eval.batch_size < 1:
        raise ValueError(f"eval.batch_size: expected >= 1 scenes, got {cfg.eval.batch_size}")
    if cfg.eval.batch_size > cfg.pdms.scene_cache_size:
        raise ValueError(f"eval.batch_size ({cfg.eval.batch_size}): expected <= pdms.scene_cache_size "
                         f"({cfg.pdms.scene_cache_size}), or each scene's PDM-Closed rollout is computed twice")


def markdown_table(summary: dict, label: str, best_of: int) -> str:
    names = method_labels(label, best_of)
    lines = ["| Method | " + " | ".join(METRIC_LABELS[m] for m in METRICS) + " |",
             "|---|" + "---:|" * len(METRICS)]
    for key, name in names.items():
        lines.append(f"| {name} | " + " | ".join(f"{summary[key][m]:.1f}" for m in METRICS) + " |")
    return "\n".join(lines) + "\n"


# --- sweeps (paper Figures 6-7) ----------------------------------------------------------------------------


def _mean_rows(sums: dict[tuple, dict[str, float]], counts: dict[tuple, int], keys: tuple[str, ...]) -> list[dict]:
    """Per sweep point: its settings, the mean of each value (x100 for the PDMS metrics) and the scene count."""
    return [{**dict(zip(keys, k)), **{m: (100.0 if m in METRICS else 1.0) * v / counts[k] for m, v in sums[k].items()},
             "samples": counts[k]} for k in sorted(sums)]


def _accumulate(sums: dict, counts: dict, key: tuple, metrics: dict[str, float]) -> None:
    acc = sums.setdefault(key, {m: 0.0 for m in metrics})
    for m, v in metrics.items():
        acc[m] += float(v)
    counts[key] = counts.get(key, 0) + 1


def sweep_draft_edit(planner: Planner, samples: Iterable[Sample], cfg: Config, max_steps: int) -> list[dict]:
    """Single-trajectory PDMS for S_draft = 1 ... max_steps and K = 0 ... max_steps AutoEdit rounds. One decode
    per S_draft with K = max_steps serves every K: the rollout records the state after each round."""
    if max_steps < 1:
        raise ValueError(f"eval.sweep_steps: expected >= 1, got {max_steps}")
    _check_batch(cfg)
    runner, scorer = ScenePlanner(planner, int(cfg.eval.seed), bool(cfg.decode.greedy)), Scorer(cfg.pdms)
    sums, counts = {}, {}
    grid = [(s, k) for s in range(1, max_steps + 1) for k in range(max_steps + 1)]
    for batch in batched(samples, int(cfg.eval.batch_size)):
        cache = runner.encode(batch)
        states = []
        for s in range(1, max_steps + 1):
            plans = runner.plan(cache, decode_config(cfg.decode, n_goals=1, s_draft=s, k_edit=max_steps))
            states.append(plans.rollout.states[:, s:])  # (B, K + 1, 16): after drafting, after each round
        candidates = runner.poses(torch.cat(states, dim=1))  # (B, len(grid), 8, 3)
        scores = score_candidates(scorer, batch, candidates)
        for i in range(len(batch)):
            for c, key in enumerate(grid):
                _accumulate(sums, counts, key, {m: scores[m][i, c] for m in METRICS})
    return _mean_rows(sums, counts, ("s_draft", "k_edit"))


def sweep_goals(planner: Planner, samples: Iterable[Sample], cfg: Config, radii: Sequence[float],
                max_goals: int) -> list[dict]:
    """Best-of-N PDMS (oracle over the final plans) for N = 1 ... max_goals and each NMS radius. Goals come
    most confident first, so the best of the first N of a max_goals decode is the best-of-N decode (exactly so
    when greedy: greedy NMS keeps in confidence order). `goals_valid` is the mean count of NMS survivors."""
    if max_goals < 1 or not radii:
        raise ValueError(f"sweep_goals: expected max_goals >= 1 and radii, got {max_goals}, {list(radii)}")
    _check_batch(cfg)
    runner, scorer = ScenePlanner(planner, int(cfg.eval.seed), bool(cfg.decode.greedy)), Scorer(cfg.pdms)
    sums, counts = {}, {}
    for batch in batched(samples, int(cfg.eval.batch_size)):
        cache = runner.encode(batch)
        finals, valids = [], []
        for r in radii:
            plans = runner.plan(cache, decode_config(cfg.decode, n_goals=max_goals, nms_radius_m=float(r)))
            finals.append(plans.final_tokens[:, :, 0])
            valids.append(plans.goals.valid.cpu().numpy())
        scores = score_candidates(scorer, batch, runner.poses(torch.cat(finals, dim=1)))
        for i in range(len(batch)):
            for j, r in enumerate(radii):
                cols = slice(j * max_goals, (j + 1) * max_goals)
                pdms = np.where(valids[j][i], scores["pdms"][i, cols], -np.inf)
                for n in range(1, max_goals + 1):
                    best = j * max_goals + int(np.argmax(pdms[:n]))
                    metrics = {m: scores[m][i, best] for m in METRICS}
                    metrics["goals_valid"] = float(valids[j][i, :n].sum())
                    _accumulate(sums, counts, (float(r), n), metrics)
    return _mean_rows(sums, counts, ("nms_radius_m", "n_goals"))
