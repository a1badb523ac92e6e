"""Decode schedules (`decode.schedule`): which steps each frame of a stream runs.

- draft_edit: every frame is a full frame: the decision (goal posterior, top-k + NMS), S_draft drafting steps and
  K AutoEdit rounds (pipeline.decode.plan).
- asd, Alternating Step Decode (paper §5, eq. asd_t2t): each ego's frames alternate full frames and lite frames. A
  lite frame carries the previous frame's plan into the current ego frame and runs 1 + decode.lite_k_edit steps
  (pipeline.decode.asd): no goal pass, no NMS.

Frames come in each ego's time order, as `prepare` writes them. A frame is lite when the schedule has lite frames
and the last frame seen of its ego (Sample.ego_cluster) is the one a plan step (0.5 s) earlier and ran full; a new
stream, a gap or a frame out of order starts with a full frame. Both kinds give the same per-goal-slot record
(FramePlans), a lite frame's one plan in slot 0 and its other slots invalid.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.config import FULL, LITE, DecodeConfig, Schedule
from pipeline.decode.asd import carry_plan, lite_plan
from pipeline.decode.plan import plan_cached
from pipeline.decode.protocol import CachedPlanner
from pipeline.decode.steps import Rollout
from pipeline.model.kv import PromptCache
from pipeline.scene import PLAN_DT, Sample
from pipeline.tokens import ACTION_TOKENS


@dataclass(frozen=True)
class FramePlans:
    """The plans of B frames, in frame order, over N_g goal slots (one draft per goal)."""

    kinds: tuple[str, ...]  # (B,) FULL or LITE
    goals_xy: torch.Tensor  # (B, N_g, 2) the goal cells' centres (a lite frame: its drafted goal)
    valid: torch.Tensor  # (B, N_g) bool: the slot holds a goal (invalid slots repeat slot 0)
    drafted: torch.Tensor  # (B, N_g, 16) tokens after the drafting steps, before AutoEdit
    final: torch.Tensor  # (B, N_g, 16) tokens after AutoEdit
    edit_rounds: torch.Tensor  # (B, K) goal 0's tokens rewritten by each AutoEdit round (K: the frame kinds' most)


@dataclass(frozen=True)
class _Seen:
    step: int  # the frame's t0 in plan steps
    kind: str
    plan_xy: torch.Tensor  # (8, 2) its goal-0 plan in its own ego frame


def _step(sample: Sample) -> int:
    return round(float(sample.meta["t0"]) / PLAN_DT)


class StreamPlanner:
    """Plans batches of frames of ego streams under `cfg.schedule`, remembering each ego's last frame. One planner
    per pass over a split: a second pass would carry the first pass's plans into it."""

    def __init__(self, planner: CachedPlanner, cfg: DecodeConfig, generator: torch.Generator | None = None):
        self.planner, self.cfg, self.generator = planner, cfg, generator
        self._seen: dict[str, _Seen] = {}

    def kinds(self, samples: Sequence[Sample]) -> list[str]:
        """Each frame's kind, in order, as if every frame before it had been planned (this batch included)."""
        last = {key: (seen.step, seen.kind) for key, seen in self._seen.items()}
        out = []
        for s in samples:
            before = last.get(s.ego_cluster)
            lite = self.cfg.schedule == Schedule.asd and before == (_step(s) - 1, FULL)
            out.append(LITE if lite else FULL)
            last[s.ego_cluster] = (_step(s), out[-1])
        return out

    def plan(self, samples: Sequence[Sample], cache: PromptCache) -> FramePlans:
        """Plans for B frames whose prompts (row b: frame b) are encoded in `cache`. Full frames first: a lite
        frame's previous frame may be earlier in the same batch."""
        kinds = self.kinds(samples)
        tok, n_goals = self.planner.tokenizer, self.cfg.n_goals
        device = cache.prompt_valid.device
        drafted = torch.zeros(len(samples), n_goals, ACTION_TOKENS, dtype=torch.long, device=device)
        final, valid = torch.zeros_like(drafted), torch.zeros(len(samples), n_goals, dtype=torch.bool, device=device)
        goals_xy = torch.zeros(len(samples), n_goals, 2, device=device)
        rounds = max(self.cfg.k_edit, self.cfg.lite_k_edit if self.cfg.schedule == Schedule.asd else 0)
        edit_rounds = torch.zeros(len(samples), rounds, dtype=torch.long, device=device)
        plans_xy: list[torch.Tensor | None] = [None] * len(samples)  # each frame's goal-0 plan, its own ego frame
        full = [i for i, k in enumerate(kinds) if k == FULL]
        if full:
            rows = torch.tensor(full, device=device)
            plans = plan_cached(self.planner, cache.select(rows), self.cfg, generator=self.generator)
            drafted[rows], final[rows] = plans.drafted_tokens[:, :, 0], plans.final_tokens[:, :, 0]
            valid[rows], goals_xy[rows] = plans.goals.valid, plans.goals.xy.to(goals_xy.dtype)
            per_round = rewrites_per_round(plans.rollout)
            edit_rounds[rows, :per_round.shape[1]] = plans.grid(per_round)[:, 0, 0]
            for i, xy in zip(full, tok.detokenize(final[rows, 0])):
                plans_xy[i] = xy
        lite = [i for i, k in enumerate(kinds) if k == LITE]
        if lite:
            rows = torch.tensor(lite, device=device)
            in_batch = {(samples[i].ego_cluster, _step(samples[i])): plans_xy[i] for i in full}

            def previous_plan(s: Sample) -> torch.Tensor:  # the frame before: in this batch, else the last one seen
                key = (s.ego_cluster, _step(s) - 1)
                return in_batch[key] if key in in_batch else self._seen[s.ego_cluster].plan_xy

            previous = torch.stack([previous_plan(samples[i]) for i in lite])
            pose = torch.from_numpy(np.stack([samples[i].ego_history[-2, :3] for i in lite])).to(previous)
            rollout = lite_plan(self.planner, cache.select(rows), carry_plan(previous, pose), self.cfg,
                                generator=self.generator)
            drafted[rows] = rollout.drafted[:, None].expand(-1, n_goals, -1)
            final[rows] = rollout.final[:, None].expand(-1, n_goals, -1)
            valid[rows, 0] = True
            per_round = rewrites_per_round(rollout)
            edit_rounds[rows, :per_round.shape[1]] = per_round
            lite_xy = tok.detokenize(rollout.final)
            goals_xy[rows] = lite_xy[:, -1:].expand(-1, n_goals, -1).to(goals_xy.dtype)
            for i, xy in zip(lite, lite_xy):
                plans_xy[i] = xy
        for s, kind, xy in zip(samples, kinds, plans_xy):  # in frame order: each ego's last frame stays
            self._seen[s.ego_cluster] = _Seen(_step(s), kind, xy)
        return FramePlans(tuple(kinds), goals_xy, valid, drafted, final, edit_rounds)


def rewrites_per_round(rollout: Rollout) -> torch.Tensor:
    """(R, K) tokens each AutoEdit round of each row rewrote."""
    return rollout.changed[:, rollout.in_phase("edit")].sum(-1)


def full_frames_only(cfg: DecodeConfig) -> DecodeConfig:
    """cfg under the draft_edit schedule (for work that only has full frames: the sweeps, RL's scene batches)."""
    return dataclasses.replace(cfg, schedule=Schedule.draft_edit)
