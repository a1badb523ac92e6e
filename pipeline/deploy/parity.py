"""How closely the exported graphs reproduce the torch planner, on the same inputs. A full frame: the prompt
graph's K/V and goal logits (the merged prefill + goal) against torch's two-pass path (prompt, then an action
pass over the fully masked block) and the goal posterior read from them, the logits of a random token block, and
the plans of the whole decision - draft - reflect loop. An ASD lite frame (one export serves both schedules, so
both frame kinds are checked whatever decode.schedule says): the prefill graph's K/V, the logits on the carried
plan and the plans, from each scene's full plan carried as if the ego had stood still."""

from __future__ import annotations

import dataclasses

import torch

from pipeline.config import DecodeConfig
from pipeline.decode.asd import carry_plan, lite_plan, lite_tokens
from pipeline.decode.plan import plan_cached
from pipeline.decode.protocol import goal_log_posterior, goal_logits
from pipeline.deploy.protocol import DeployedPlanner
from pipeline.model.inputs import PlannerInputs
from pipeline.model.kv import PromptCache
from pipeline.model.planner import Planner
from pipeline.tokens import ACTION_TOKENS, TrajectoryTokenizer

# The figures export.parity_* tolerances judge (pipeline.deploy.checks): differences held under a maximum, shares
# of identical plans held over a minimum.
KV_GAPS = ("prompt_kv_max_abs_diff", "lite_prompt_kv_max_abs_diff")
LOGIT_GAPS = ("goal_logits_max_abs_diff", "goal_log_posterior_max_abs_diff", "action_logits_max_abs_diff",
              "lite_action_logits_max_abs_diff")
PLAN_SHARES = ("final_plans_equal", "lite_plans_equal")


def carried_standing_still(tokenizer: TrajectoryTokenizer, plan_tokens: torch.Tensor) -> torch.Tensor:
    """(R, 16) a full frame's plan -> (R, 7, 2) the lite frame's carried waypoints, the ego not having moved (the
    check scenes are not consecutive frames; the lite frame's work does not depend on the pose)."""
    return carry_plan(tokenizer.detokenize(plan_tokens), torch.zeros(plan_tokens.shape[0], 3))


def _logit_gap(a: torch.Tensor, b: torch.Tensor) -> tuple[float, bool]:
    """Largest |a - b| over the finite logits, and whether both have -inf at the same places."""
    finite = torch.isfinite(a)
    same_support = bool(torch.equal(finite, torch.isfinite(b)))
    gap = float((a[finite] - b[finite]).abs().max()) if finite.any() else 0.0
    return gap, same_support


def _kv_gap(a: PromptCache, b: PromptCache) -> float:
    """Largest |a - b| over every layer's K and V (NaN stays NaN)."""
    return float(torch.stack([(x - y).abs().max() for x, y in zip(a.keys + a.values, b.keys + b.values)]).max())


def _plans_equal(a: torch.Tensor, b: torch.Tensor) -> float:
    """The share of (..., 16) plans whose every token is the same."""
    return float((a == b).all(-1).float().mean())


@torch.no_grad()
def parity_report(planner: Planner, runtime: DeployedPlanner, inputs: PlannerInputs, decode: DecodeConfig,
                  seed: int = 0) -> dict:
    """Greedy plans of both (decode.greedy is forced on) and their logits; positions are in metres."""
    planner = planner.cpu().eval()
    tok = planner.tokenizer
    inputs = inputs.to("cpu")
    ref_cache = planner.encode_prompt(inputs)
    cache, lite_cache = runtime.encode_prompt_with_goal(inputs), runtime.encode_prompt(inputs)
    tokens = torch.randint(0, tok.mask_id + 1, (inputs.batch_size, ACTION_TOKENS),
                           generator=torch.Generator().manual_seed(seed))
    goal_logit_gap, goal_logit_support = _logit_gap(goal_logits(planner, ref_cache), goal_logits(runtime, cache))
    goal_gap, goal_support = _logit_gap(goal_log_posterior(planner, ref_cache), goal_log_posterior(runtime, cache))
    step_gap, step_support = _logit_gap(planner.action_logits(ref_cache, tokens), runtime.action_logits(cache, tokens))
    greedy = dataclasses.replace(decode, greedy=True)
    ref, got = plan_cached(planner, ref_cache, greedy), plan_cached(runtime, cache, greedy)
    xy_gap = tok.detokenize(ref.final_tokens) - tok.detokenize(got.final_tokens)
    carried = carried_standing_still(tok, ref.final_tokens[:, 0, 0])
    lite_start = lite_tokens(tok, carried)
    lite_gap, lite_support = _logit_gap(planner.action_logits(ref_cache, lite_start),
                                        runtime.action_logits(lite_cache, lite_start))
    ref_lite = lite_plan(planner, ref_cache, carried, greedy)
    got_lite = lite_plan(runtime, lite_cache, carried, greedy)
    lite_xy_gap = tok.detokenize(ref_lite.final) - tok.detokenize(got_lite.final)
    return {
        "scenes": inputs.batch_size,
        "schedule": decode.schedule.value,
        "n_goals": int(greedy.n_goals),
        "prompt_kv_max_abs_diff": _kv_gap(ref_cache, cache),
        "lite_prompt_kv_max_abs_diff": _kv_gap(ref_cache, lite_cache),
        "goal_from_prompt_graph": cache.goal_logits is not None,  # the merged prefill + goal, no goal action pass
        "goal_logits_max_abs_diff": goal_logit_gap,
        "goal_log_posterior_max_abs_diff": goal_gap,
        "action_logits_max_abs_diff": step_gap,
        "lite_action_logits_max_abs_diff": lite_gap,
        "same_vocabulary_support": goal_logit_support and goal_support and step_support and lite_support,
        "goals_equal": float((ref.goals.tokens == got.goals.tokens).all(-1).float().mean()),
        "drafted_tokens_equal": float((ref.drafted_tokens == got.drafted_tokens).float().mean()),
        "final_tokens_equal": float((ref.final_tokens == got.final_tokens).float().mean()),
        "final_plans_equal": _plans_equal(ref.final_tokens, got.final_tokens),
        "final_waypoint_max_diff_m": float(xy_gap.norm(dim=-1).max()),
        "lite_drafted_tokens_equal": float((ref_lite.drafted == got_lite.drafted).float().mean()),
        "lite_final_tokens_equal": float((ref_lite.final == got_lite.final).float().mean()),
        "lite_plans_equal": _plans_equal(ref_lite.final, got_lite.final),
        "lite_final_waypoint_max_diff_m": float(lite_xy_gap.norm(dim=-1).max()),
    }
