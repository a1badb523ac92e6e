"""Alternating Step Decode (paper §5, eq. asd_t2t): in a stream of frames one plan step (0.5 s) apart, full-step
frames run decision - draft - reflect, and each lite-step frame reuses the previous frame's plan:

    tau~(t) = T_{t-1 -> t}(Shift(tau^(t-1))),   x^(t,0) = Tok(tau~(t)),   x^(t) = T2TEdit^{S'}(x^(t,0), c^(t))

Shift drops the waypoint whose time has passed, T_{t-1 -> t} carries the other seven into the current ego frame
(a rigid transform by the previous ego pose as the current frame sees it), and the new last waypoint -- the
goal, whose 4 s horizon now ends half a second later -- starts as [MASK]. S' = 1 + decode.lite_k_edit steps:
one draft step commits the goal, then lite_k_edit AutoEdit rounds correct the carried waypoints (the goal stays,
as in every AutoEdit round). No goal pass, no NMS, one drafting step instead of S_draft. Which frames run lite is
pipeline.decode.schedules' business.
"""

from __future__ import annotations

import functools

import torch

from pipeline.config import DecodeConfig
from pipeline.decode.autoedit import autoedit_steps
from pipeline.decode.draft import draft_step
from pipeline.decode.policy import Sampling
from pipeline.decode.protocol import CachedPlanner, require_eval_mode
from pipeline.decode.steps import Rollout, Step, run_steps
from pipeline.model.kv import PromptCache
from pipeline.tokens import GOAL_POSITIONS, TrajectoryTokenizer


def carry_plan(previous_xy: torch.Tensor, previous_pose: torch.Tensor) -> torch.Tensor:
    """(R, 8, 2) the previous frame's plan in its own ego frame, (R, 3) the previous ego pose (x, y, heading) in
    the current ego frame -> (R, 7, 2): its waypoints 2 ... 8 in the current frame, now waypoints 1 ... 7."""
    x, y, h = (previous_pose[:, i, None] for i in range(3))
    c, s = torch.cos(h), torch.sin(h)
    px, py = previous_xy[:, 1:, 0], previous_xy[:, 1:, 1]
    return torch.stack([x + c * px - s * py, y + s * px + c * py], dim=-1)


def lite_tokens(tokenizer: TrajectoryTokenizer, carried_xy: torch.Tensor) -> torch.Tensor:
    """(R, 7, 2) carried waypoints -> (R, 16) tokens: theirs at positions 0 ... 13, [MASK] at the goal's."""
    padded = torch.cat([carried_xy, carried_xy[:, -1:]], dim=1)  # the eighth is overwritten by [MASK]
    tokens = tokenizer.tokenize(padded).tokens
    tokens[:, list(GOAL_POSITIONS)] = tokenizer.mask_id
    return tokens


def lite_steps(mask_id: int, k_edit: int, threshold: float, sampling: Sampling) -> list[Step]:
    goal = Step("draft", functools.partial(draft_step, mask_id=mask_id, n_commit=len(GOAL_POSITIONS),
                                           sampling=sampling))
    return [goal, *autoedit_steps(k_edit, threshold, sampling)]


@torch.no_grad()
def lite_plan(planner: CachedPlanner, cache: PromptCache, carried_xy: torch.Tensor, cfg: DecodeConfig,
              generator: torch.Generator | None = None) -> Rollout:
    """The lite-step frame for B scenes (row r of `cache` is scene r): S' = 1 + cfg.lite_k_edit steps on the
    carried plan. Greedy or sampled per cfg.greedy, AutoEdit's commit threshold cfg.edit_threshold."""
    require_eval_mode(planner, "lite_plan")
    sampling = Sampling.from_config(cfg, generator)
    steps = lite_steps(planner.tokenizer.mask_id, cfg.lite_k_edit, cfg.edit_threshold, sampling)
    tokens = lite_tokens(planner.tokenizer, carried_xy.to(cache.prompt_valid.device))
    return run_steps(planner, cache, tokens, steps, sampling.temperature)
