"""Decision - draft - reflect (paper eq. 3), batched: many scenes x N_g goals x I drafts per goal.

    plans = plan(planner, inputs, cfg.decode)                    # greedy or sampled per cfg.decode.greedy
    plans.final_tokens                                           # (B, N_g, I, 16) after AutoEdit
    planner.tokenizer.to_poses(plans.drafted_tokens)             # (B, N_g, I, 8, 3) for the PDM scorer
    plans.rollout                                                # the recorded states for RL

The prompt is encoded once per scene; its KV is fanned out once to the B * N_g * I action rows (`rows`), which
then go through one action pass per step: one goal pass, S_draft drafting steps, K AutoEdit rounds. Rows are
ordered scene-major, then goal, then draft. Tokens stay on the model's device; the only host work per step is
launching it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pipeline.config import DecodeConfig
from pipeline.decode.autoedit import autoedit_steps
from pipeline.decode.draft import draft_steps, initial_tokens
from pipeline.decode.goals import Goals, propose_goals
from pipeline.decode.policy import Sampling
from pipeline.decode.protocol import CachedPlanner, goal_log_posterior, require_eval_mode
from pipeline.decode.steps import Rollout, Step, run_steps
from pipeline.model.inputs import PlannerInputs
from pipeline.model.kv import PromptCache


@dataclass(frozen=True)
class Plans:
    goals: Goals  # (B, N_g)
    rollout: Rollout  # B * N_g * I rows
    rows: torch.Tensor  # (B * N_g * I,) the scene (prompt row) of each action row
    drafts_per_goal: int

    def grid(self, tokens: torch.Tensor) -> torch.Tensor:
        """(R, ...) row-major per-row values -> (B, N_g, I, ...)."""
        b, g = self.goals.valid.shape
        return tokens.reshape(b, g, self.drafts_per_goal, *tokens.shape[1:])

    @property
    def drafted_tokens(self) -> torch.Tensor:
        return self.grid(self.rollout.drafted)

    @property
    def final_tokens(self) -> torch.Tensor:
        return self.grid(self.rollout.final)


def decoding_steps(cfg: DecodeConfig, mask_id: int, sampling: Sampling) -> list[Step]:
    return (draft_steps(cfg.s_draft, mask_id, sampling)
            + autoedit_steps(cfg.k_edit, cfg.edit_threshold, sampling))


@torch.no_grad()
def plan_cached(planner: CachedPlanner, cache: PromptCache, cfg: DecodeConfig, *, drafts_per_goal: int = 1,
                generator: torch.Generator | None = None) -> Plans:
    """Plans for the B scenes of an encoded prompt. `generator` drives every sampled step (goals, drafting,
    AutoEdit) when cfg.greedy is off; the same generator state gives the same plans."""
    require_eval_mode(planner, "plan")
    if drafts_per_goal < 1:
        raise ValueError(f"drafts_per_goal: expected >= 1, got {drafts_per_goal}")
    tok = planner.tokenizer
    sampling = Sampling.from_config(cfg, generator)
    steps = decoding_steps(cfg, tok.mask_id, sampling)  # validates the step settings before any work
    goals = propose_goals(goal_log_posterior(planner, cache), tok, cfg.n_goals, cfg.top_k,
                          cfg.nms_radius_m, sampling)
    b, g = goals.valid.shape
    fan_out = g * drafts_per_goal
    rows = torch.arange(b, device=cache.prompt_valid.device).repeat_interleave(fan_out)
    goal_tokens = goals.tokens.repeat_interleave(drafts_per_goal, dim=1).reshape(b * fan_out, 2)
    rollout = run_steps(planner, cache.select(rows), initial_tokens(goal_tokens, tok.mask_id), steps,
                        sampling.temperature)
    return Plans(goals, rollout, rows, drafts_per_goal)


def plan(planner: CachedPlanner, inputs: PlannerInputs, cfg: DecodeConfig, *, drafts_per_goal: int = 1,
         generator: torch.Generator | None = None) -> Plans:
    """Encode the prompts of `inputs` (on the planner's device) once, then `plan_cached`."""
    with torch.no_grad():
        cache = planner.encode_prompt(inputs)
    return plan_cached(planner, cache, cfg, drafts_per_goal=drafts_per_goal, generator=generator)
