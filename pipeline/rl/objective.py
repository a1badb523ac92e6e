"""The composed-rollout RL objective: paper eq. 2 with S = S_draft + S_edit (§4.4, eqs. 15-18).

For G rollouts of one scene, each a sequence of token states x^0 ... x^S (drafting steps, then AutoEdit rounds):

    L = -1/G sum_g 1/L sum_s sum_p  d^s_gp * min(r^s_gp A_g, clip(r^s_gp, 1 - eps, 1 + eps) A_g)
        + lambda_KL * 1/G sum_g 1/L sum_s sum_p  d^s_gp * k3(pi_theta, pi_ref)^s_gp

- d^s_gp = 1[x^(s+1)_gp != x^s_gp]: unmasking while drafting and rewriting while editing (eq. 17), and, with
  rl.credit_goal, the decision as transition 0 (pipeline.rl.rollout: the goal tokens unmasked from the fully
  masked block). With drafting-only credit (rl.credit_edit=false) the AutoEdit steps' indicators are 0: the
  ablation that isolates the composed rollout.
- r^s_gp = pi_theta(x^(s+1)_gp | x^s) / pi_old(x^(s+1)_gp | x^s), the committed token given the previous state.
- A_g = R_g - mean_j R_j, the group-relative advantage (eq. 16), without division by the group's spread; or
  (rl.baseline=goal) per transition, `goal_conditioned_advantages`.
- The sum over s and p is divided by L = 16 positions, not by the number of transitions, as written.
- KL: the k3 estimator exp(q) - q - 1, q = log pi_ref - log pi_theta, on the same credited transitions
  (an unbiased, non-negative estimate of KL(pi_theta || pi_ref) from tokens drawn by the policy).
Scenes are averaged: every scene has G rows, so the mean over all B * G rows is the mean over scenes of 1/G sum_g.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from pipeline.decode.steps import PHASES

GOAL_PHASE = "goal"  # the decision step that precedes the decoder's drafting and AutoEdit steps
TRANSITION_PHASES = (GOAL_PHASE, *PHASES)


def group_advantages(rewards: torch.Tensor) -> torch.Tensor:
    """(B, G) rewards -> (B, G) A_g = R_g - the mean of its scene's group."""
    if rewards.ndim != 2 or rewards.shape[1] < 1:
        raise ValueError(f"rewards: expected (scenes, G >= 1), got {tuple(rewards.shape)}")
    return rewards - rewards.mean(dim=1, keepdim=True)


def goal_conditioned_advantages(rewards: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N_g, I) rewards (I drafts per goal) -> advantages (B, N_g, I) of the goal step, A = mean of the
    goal's drafts - mean of the scene's group, and of the steps after it, A = R - mean of the goal's drafts.

    A baseline may depend on everything decided before the transition it scores without biasing the policy
    gradient; once the goal is fixed, the other goals' rewards say nothing about the drafting and AutoEdit
    tokens, so their baseline is the goal's own mean."""
    if rewards.ndim != 3 or rewards.shape[2] < 1:
        raise ValueError(f"rewards: expected (scenes, goals, drafts per goal), got {tuple(rewards.shape)}")
    per_goal = rewards.mean(dim=2, keepdim=True)
    goal = (per_goal - rewards.mean(dim=(1, 2), keepdim=True)).expand_as(rewards)
    return goal, rewards - per_goal


def credited_transitions(changed: torch.Tensor, phases: Sequence[str], credit_edit: bool) -> torch.Tensor:
    """(R, S, L) bool indicator d^s_p of the transitions that receive credit: every changed token, or with
    credit_edit False all but those of the AutoEdit steps."""
    if changed.ndim != 3 or changed.shape[1] != len(phases):
        raise ValueError(f"changed: expected (R, S={len(phases)}, L), got {tuple(changed.shape)}")
    unknown = set(phases) - set(TRANSITION_PHASES)
    if unknown:
        raise ValueError(f"phases: expected each of {TRANSITION_PHASES}, got {sorted(unknown)}")
    if credit_edit:
        return changed
    kept = torch.tensor([p != "edit" for p in phases], dtype=torch.bool, device=changed.device)
    return changed & kept[None, :, None]


def k3_kl(log_prob: torch.Tensor, ref_log_prob: torch.Tensor) -> torch.Tensor:
    """Per-token k3 estimate of KL(pi || pi_ref) from tokens drawn by pi: exp(q) - q - 1, q = log pi_ref - log pi."""
    q = ref_log_prob - log_prob
    return torch.expm1(q) - q


@dataclass(frozen=True)
class ObjectiveTerms:
    loss: torch.Tensor  # scalar to minimise: policy + lambda_KL * kl
    policy: torch.Tensor  # scalar: minus the clipped surrogate
    kl: torch.Tensor  # scalar: the k3 KL estimate, averaged like the surrogate (0 when no reference is given)
    clip_fraction: torch.Tensor  # share of credited tokens where the clip is active (their gradient is 0)
    ratio_min: torch.Tensor  # over credited tokens (1 where there are none)
    ratio_max: torch.Tensor
    credited: torch.Tensor  # number of credited tokens

    def detached(self) -> dict[str, float]:
        return {name: float(getattr(self, name).detach()) for name in self.__dataclass_fields__}


def clipped_objective(log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor,
                      credit: torch.Tensor, clip_eps: float, ref_log_prob: torch.Tensor | None = None,
                      lambda_kl: float = 0.0) -> ObjectiveTerms:
    """Eq. 2 over R = B * G rollout rows. log_prob (R, S, L) log pi_theta of each committed token given the
    previous state (with gradients), old_log_prob and ref_log_prob the same under pi_old and pi_ref (no
    gradients), advantages (R,) one per rollout or (R, S) one per transition, credit (R, S, L) bool from
    `credited_transitions`."""
    if not clip_eps > 0:
        raise ValueError(f"rl.clip_eps: expected > 0, got {clip_eps}")
    if lambda_kl < 0:
        raise ValueError(f"rl.lambda_kl: expected >= 0, got {lambda_kl}")
    if lambda_kl > 0 and ref_log_prob is None:
        raise ValueError("rl.lambda_kl > 0 needs the reference policy's log-probabilities")
    shapes = {"old_log_prob": old_log_prob, "credit": credit}
    if ref_log_prob is not None:
        shapes["ref_log_prob"] = ref_log_prob
    for name, t in shapes.items():
        if t.shape != log_prob.shape:
            raise ValueError(f"{name}: expected shape {tuple(log_prob.shape)}, got {tuple(t.shape)}")
    if advantages.shape not in (log_prob.shape[:1], log_prob.shape[:2]):
        raise ValueError(f"advantages: expected ({log_prob.shape[0]},) or {tuple(log_prob.shape[:2])}, got "
                         f"{tuple(advantages.shape)}")
    n_positions = log_prob.shape[-1]
    zero = torch.zeros((), dtype=log_prob.dtype, device=log_prob.device)

    def average(per_token: torch.Tensor) -> torch.Tensor:  # 1/rows sum_rows 1/L sum_s sum_p d * value
        return torch.where(credit, per_token, zero).sum(dim=(1, 2)).div(n_positions).mean()

    ratio = torch.exp(log_prob - old_log_prob)
    adv = advantages.to(log_prob.dtype).reshape(*advantages.shape, *(1,) * (3 - advantages.ndim))
    clipped = ratio.clamp(1.0 - clip_eps, 1.0 + clip_eps)
    policy = -average(torch.minimum(ratio * adv, clipped * adv))
    kl = average(k3_kl(log_prob, ref_log_prob)) if ref_log_prob is not None else zero
    with torch.no_grad():
        active = ((ratio > 1.0 + clip_eps) & (adv > 0)) | ((ratio < 1.0 - clip_eps) & (adv < 0))
        n = credit.sum()
        one = torch.ones((), dtype=ratio.dtype, device=ratio.device)
        clip_fraction = (active & credit).sum() / n.clamp(min=1)
        ratio_min = torch.where(credit, ratio, one).min() if ratio.numel() else one
        ratio_max = torch.where(credit, ratio, one).max() if ratio.numel() else one
    return ObjectiveTerms(policy + lambda_kl * kl, policy, kl, clip_fraction, ratio_min, ratio_max, n)
