"""How closely the exported graphs reproduce the torch planner: logits of the goal pass and of a random token
block, and the plans of the whole decision - draft - reflect loop, on the same inputs; under decode.schedule=asd
also the lite frame's plans, from each scene's full plan carried as if the ego had stood still."""

from __future__ import annotations

import dataclasses

import torch

from pipeline.config import DecodeConfig, Schedule
from pipeline.decode.asd import carry_plan, lite_plan
from pipeline.decode.plan import plan
from pipeline.decode.protocol import CachedPlanner, goal_log_posterior
from pipeline.model.inputs import PlannerInputs
from pipeline.model.planner import Planner
from pipeline.tokens import ACTION_TOKENS


def _logit_gap(a: torch.Tensor, b: torch.Tensor) -> tuple[float, bool]:
    """Largest |a - b| over the finite logits, and whether both have -inf at the same places."""
    finite = torch.isfinite(a)
    same_support = bool(torch.equal(finite, torch.isfinite(b)))
    gap = float((a[finite] - b[finite]).abs().max()) if finite.any() else 0.0
    return gap, same_support


@torch.no_grad()
def parity_report(planner: Planner, runtime: CachedPlanner, inputs: PlannerInputs, decode: DecodeConfig,
                  seed: int = 0) -> dict:
    """Greedy plans of both (decode.greedy is forced on) and their logits; positions are in metres."""
    planner = planner.cpu().eval()
    inputs = inputs.to("cpu")
    ref_cache, cache = planner.encode_prompt(inputs), runtime.encode_prompt(inputs)
    tokens = torch.randint(0, planner.tokenizer.mask_id + 1, (inputs.batch_size, ACTION_TOKENS),
                           generator=torch.Generator().manual_seed(seed))
    goal_gap, goal_support = _logit_gap(goal_log_posterior(planner, ref_cache), goal_log_posterior(runtime, cache))
    step_gap, step_support = _logit_gap(planner.action_logits(ref_cache, tokens), runtime.action_logits(cache, tokens))
    greedy = dataclasses.replace(decode, greedy=True)
    ref, got = plan(planner, inputs, greedy), plan(runtime, inputs, greedy)
    xy_gap = planner.tokenizer.detokenize(ref.final_tokens) - planner.tokenizer.detokenize(got.final_tokens)
    report = {
        "scenes": inputs.batch_size,
        "schedule": decode.schedule.value,
        "n_goals": int(greedy.n_goals),
        "prompt_kv_max_abs_diff": max(float((a - b).abs().max()) for a, b in zip(ref_cache.keys + ref_cache.values,
                                                                                  cache.keys + cache.values)),
        "goal_log_posterior_max_abs_diff": goal_gap,
        "action_logits_max_abs_diff": step_gap,
        "same_vocabulary_support": goal_support and step_support,
        "goals_equal": float((ref.goals.tokens == got.goals.tokens).all(-1).float().mean()),
        "drafted_tokens_equal": float((ref.drafted_tokens == got.drafted_tokens).float().mean()),
        "final_tokens_equal": float((ref.final_tokens == got.final_tokens).float().mean()),
        "final_waypoint_max_diff_m": float(xy_gap.norm(dim=-1).max()),
    }
    if decode.schedule == Schedule.asd:
        carried = carry_plan(planner.tokenizer.detokenize(ref.final_tokens[:, 0, 0]), torch.zeros(inputs.batch_size, 3))
        ref_lite, got_lite = lite_plan(planner, ref_cache, carried, greedy), lite_plan(runtime, cache, carried, greedy)
        report["lite_final_tokens_equal"] = float((ref_lite.final == got_lite.final).float().mean())
    return report
