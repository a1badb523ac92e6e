"""The composed-rollout objective (paper eq. 2, §4.4): against a loop-by-loop transcription of eq. 2, on hand cases,
and on real recorded rollouts of a small planner through the decoder's replay."""

import math

import pytest
import torch

from pipeline.decode.plan import plan
from pipeline.errors import ConfigError
from pipeline.rl.objective import (
    clipped_objective,
    credited_transitions,
    goal_conditioned_advantages,
    group_advantages,
    k3_kl,
)
from pipeline.rl.rollout import Rollouts, rollout_decode_config, transition_log_probs
from pipeline.tokens import GOAL_POSITIONS
from tests.factories import config_planner as tiny_planner
from tests.factories import random_inputs
from tests.factories import rl_config as tiny_config


def recorded_rollouts(cfg, planner, b: int = 3, seed: int = 0) -> Rollouts:
    inputs = random_inputs(planner, b, seed)
    plans = plan(planner, inputs, rollout_decode_config(cfg), drafts_per_goal=cfg.rl.drafts_per_goal,
                 generator=torch.Generator().manual_seed(seed))
    return Rollouts(tuple([None] * b), inputs, plans)


def eq2_by_loops(log_prob, old, adv, changed, eps, ref=None, lam=0.0) -> float:
    """Eq. 2 for one group (rows = g), written as its sums: -1/G sum_g 1/L sum_s sum_p 1[...] min(...) + KL."""
    g_n, s_n, l_n = len(changed), len(changed[0]), len(changed[0][0])
    policy = kl = 0.0
    for g in range(g_n):
        row_policy = row_kl = 0.0
        for s in range(s_n):
            for p in range(l_n):
                if not changed[g][s][p]:
                    continue
                r = math.exp(log_prob[g][s][p] - old[g][s][p])
                row_policy += min(r * adv[g], min(max(r, 1 - eps), 1 + eps) * adv[g])
                if ref is not None:
                    q = ref[g][s][p] - log_prob[g][s][p]
                    row_kl += math.exp(q) - q - 1
        policy += row_policy / l_n
        kl += row_kl / l_n
    return -policy / g_n + lam * kl / g_n


# --- the objective on its own -------------------------------------------------------------------------------


def test_the_rollout_policy_samples_full_frames_and_refuses_the_asd_schedule():
    cfg = tiny_config("rl.temperature=0.5", "rl.n_goals=2")
    policy = rollout_decode_config(cfg)
    assert (policy.n_goals, policy.greedy, policy.temperature, policy.s_draft) == (2, False, 0.5, cfg.decode.s_draft)
    with pytest.raises(ConfigError, match="decode.schedule=asd: RL rolls out full frames"):
        rollout_decode_config(tiny_config("decode.schedule=asd"))


def test_group_advantage_is_reward_minus_group_mean():
    rewards = torch.tensor([[1.0, 0.5, 0.0, 0.5], [0.9, 0.9, 0.9, 0.9]])
    expected = torch.tensor([[0.5, 0.0, -0.5, 0.0], [0.0, 0.0, 0.0, 0.0]])
    assert torch.allclose(group_advantages(rewards), expected)
    with pytest.raises(ValueError, match="rewards"):
        group_advantages(torch.zeros(4))


def test_goal_conditioned_advantages_hand_case():
    rewards = torch.tensor([[[1.0, 0.8], [0.2, 0.0], [0.5, 0.5]]])  # one scene, 3 goals x 2 drafts; mean 0.5
    goal, later = goal_conditioned_advantages(rewards)
    assert torch.allclose(goal, torch.tensor([[[0.4, 0.4], [-0.4, -0.4], [0.0, 0.0]]]))
    assert torch.allclose(later, torch.tensor([[[0.1, -0.1], [0.1, -0.1], [0.0, 0.0]]]))
    # the two add up to the scene-level advantage of eq. 16
    assert torch.allclose(goal + later, group_advantages(rewards.flatten(1)).view_as(rewards))


def test_per_transition_advantages():
    g = torch.Generator().manual_seed(4)
    old = -torch.rand(3, 4, 16, generator=g)
    new = old + 0.3 * torch.randn(3, 4, 16, generator=g)
    changed = torch.rand(3, 4, 16, generator=g) < 0.5
    adv = torch.tensor([0.3, -0.2, 0.1])
    per_row = clipped_objective(new, old, adv, changed, 0.2)
    per_step = clipped_objective(new, old, adv[:, None].expand(3, 4), changed, 0.2)
    assert per_row.loss.item() == pytest.approx(per_step.loss.item(), rel=1e-6)
    # step 0 with its own advantage: the loop reference, step by step
    adv2 = adv[:, None].repeat(1, 4)
    adv2[:, 0] = torch.tensor([-0.5, 0.4, 0.0])
    mixed = clipped_objective(new, old, adv2, changed, 0.2)
    expected = sum(eq2_by_loops(new[:, k:k + 1].tolist(), old[:, k:k + 1].tolist(), adv2[:, k].tolist(),
                                changed[:, k:k + 1].tolist(), 0.2) for k in range(4))
    assert mixed.loss.item() == pytest.approx(expected, rel=1e-5)


def test_k3_is_zero_at_equality_non_negative_and_hand_valued():
    logp = torch.tensor([-1.0, -2.0, -0.5])
    assert torch.equal(k3_kl(logp, logp), torch.zeros(3))
    ref = torch.tensor([-1.5, -1.0, -0.5])
    q = ref - logp
    assert torch.allclose(k3_kl(logp, ref), torch.exp(q) - q - 1)
    assert (k3_kl(torch.randn(100), torch.randn(100)) >= 0).all()


def test_matches_eq2_written_as_loops_including_both_clip_sides():
    g = torch.Generator().manual_seed(0)
    shape = (6, 5, 16)
    old = -torch.rand(shape, generator=g) * 3
    log_prob = old + torch.randn(shape, generator=g) * 0.4  # ratios well outside 1 +- 0.2 on both sides
    ref = old + torch.randn(shape, generator=g) * 0.3
    changed = torch.rand(shape, generator=g) < 0.3
    adv = torch.tensor([0.7, -0.4, 0.0, 0.2, -0.5, 0.0])
    terms = clipped_objective(log_prob, old, adv, changed, 0.2, ref, 0.05)
    expected = eq2_by_loops(log_prob.tolist(), old.tolist(), adv.tolist(), changed.tolist(), 0.2, ref.tolist(), 0.05)
    assert terms.loss.item() == pytest.approx(expected, rel=1e-5)
    assert terms.clip_fraction.item() > 0
    assert terms.credited.item() == changed.sum().item()


def test_hand_case_clip_picks_the_pessimistic_side():
    # one row, one step, two positions changed out of L = 2
    old = torch.log(torch.tensor([[[0.5, 0.5]]]))
    new = torch.log(torch.tensor([[[0.8, 0.2]]]))  # ratios 1.6 and 0.4
    changed = torch.ones(1, 1, 2, dtype=torch.bool)
    up = clipped_objective(new, old, torch.tensor([1.0]), changed, 0.2)
    # A > 0: min(1.6, 1.2) = 1.2 and min(0.4, 0.8) = 0.4 -> -(1.2 + 0.4) / 2
    assert up.policy.item() == pytest.approx(-0.8)
    assert up.clip_fraction.item() == pytest.approx(0.5)
    down = clipped_objective(new, old, torch.tensor([-1.0]), changed, 0.2)
    # A < 0: min(-1.6, -1.2) = -1.6 and min(-0.4, -0.8) = -0.8 -> (1.6 + 0.8) / 2
    assert down.policy.item() == pytest.approx(1.2)
    assert (down.ratio_min.item(), down.ratio_max.item()) == pytest.approx((0.4, 1.6))


def test_all_advantages_zero_gives_zero_policy_loss_and_no_policy_gradient():
    g = torch.Generator().manual_seed(1)
    log_prob = (-torch.rand(4, 3, 16, generator=g)).requires_grad_()
    old = log_prob.detach() + 0.3 * torch.randn(4, 3, 16, generator=g)
    terms = clipped_objective(log_prob, old, torch.zeros(4), torch.ones(4, 3, 16, dtype=torch.bool), 0.2)
    assert terms.policy.item() == 0.0 and terms.loss.item() == 0.0
    terms.loss.backward()
    assert torch.count_nonzero(log_prob.grad) == 0


def test_gradient_reaches_only_credited_tokens():
    g = torch.Generator().manual_seed(2)
    log_prob = (-torch.rand(4, 3, 16, generator=g)).requires_grad_()
    ref = log_prob.detach() - 0.2
    changed = torch.rand(4, 3, 16, generator=g) < 0.4
    terms = clipped_objective(log_prob, log_prob.detach(), torch.tensor([0.3, -0.2, 0.1, -0.2]), changed, 0.2,
                              ref, 0.1)
    terms.loss.backward()
    assert (log_prob.grad[~changed] == 0).all()
    assert (log_prob.grad[changed] != 0).all()


def test_bad_arguments_are_named():
    x = torch.zeros(2, 3, 16)
    mask = torch.ones(2, 3, 16, dtype=torch.bool)
    with pytest.raises(ValueError, match="rl.clip_eps"):
        clipped_objective(x, x, torch.zeros(2), mask, 0.0)
    with pytest.raises(ValueError, match="reference"):
        clipped_objective(x, x, torch.zeros(2), mask, 0.2, None, 0.1)
    with pytest.raises(ValueError, match="advantages"):
        clipped_objective(x, x, torch.zeros(3), mask, 0.2)
    with pytest.raises(ValueError, match="credit"):
        clipped_objective(x, x, torch.zeros(2), mask[:, :2], 0.2)
    with pytest.raises(ValueError, match="phases"):
        credited_transitions(mask, ("draft", "draft", "polish"), True)
    # drafting-only credit keeps the goal step
    assert torch.equal(credited_transitions(mask, ("goal", "draft", "edit"), False)[:, :2], mask[:, :2])
    assert not credited_transitions(mask, ("goal", "draft", "edit"), False)[:, 2].any()


# --- on recorded rollouts of a real planner -------------------------------------------------------------------


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_config()
    planner = tiny_planner(cfg)
    return cfg, planner, recorded_rollouts(cfg, planner)


def test_indicator_covers_unmasking_and_rewriting_and_drafting_only_credit_drops_edits(setup):
    cfg, planner, rollouts = setup
    record, mask_id = rollouts.record, planner.tokenizer.mask_id
    before, after = record.states[:, :-1], record.states[:, 1:]
    draft, edit = record.in_phase("draft"), record.in_phase("edit")
    full = credited_transitions(record.changed, record.phases, True)
    assert torch.equal(full, before != after)
    # drafting: every credited token was [MASK] and became concrete; each masked position is credited once
    assert (before[:, draft][full[:, draft]] == mask_id).all() and (after[:, draft][full[:, draft]] != mask_id).all()
    assert (full[:, draft].sum(dim=1) == (record.states[:, 0] == mask_id)).all()
    # AutoEdit: credited tokens were concrete and were rewritten to other concrete tokens
    assert full[:, edit].any()
    assert (before[:, edit][full[:, edit]] != mask_id).all() and (after[:, edit][full[:, edit]] != mask_id).all()
    only_draft = credited_transitions(record.changed, record.phases, False)
    assert torch.equal(only_draft[:, draft], full[:, draft]) and not only_draft[:, edit].any()


def test_first_inner_step_has_ratio_one_and_the_clip_changes_nothing(setup):
    cfg, planner, rollouts = setup
    record = rollouts.record
    credit = credited_transitions(record.changed, record.phases, True)
    adv = group_advantages(torch.randn(rollouts.n_scenes, rollouts.group_size,
                                       generator=torch.Generator().manual_seed(3))).flatten()
    grads = {}
    for name, eps in (("clipped", 0.2), ("plain", 1e9)):
        planner.zero_grad(set_to_none=True)
        log_prob = transition_log_probs(planner, rollouts)
        terms = clipped_objective(log_prob, log_prob.detach(), adv, credit, eps)
        terms.loss.backward()
        grads[name] = (terms.loss.detach(), [p.grad.clone() for p in planner.parameters()])
        assert terms.ratio_min.item() == 1.0 and terms.ratio_max.item() == 1.0
        assert terms.clip_fraction.item() == 0.0
    assert torch.equal(grads["clipped"][0], grads["plain"][0])
    for a, b in zip(grads["clipped"][1], grads["plain"][1]):
        assert torch.equal(a, b)
    # At ratio 1 the gradient is the policy gradient -1/R sum_r A_r 1/L sum d grad log pi
    planner.zero_grad(set_to_none=True)
    log_prob = transition_log_probs(planner, rollouts)
    reinforce = -(adv[:, None, None] * torch.where(credit, log_prob, 0.0)).sum((1, 2)).div(16).mean()
    reinforce.backward()
    for a, p in zip(grads["plain"][1], planner.parameters()):
        assert torch.allclose(a, p.grad, atol=1e-7, rtol=1e-5)
    # and the replay reproduces the log-probabilities the decoder recorded while sampling
    assert torch.allclose(log_prob.detach(), record.log_probs, atol=1e-5)


def test_the_goal_step_unmasks_the_goal_and_replays_the_decoders_goal_posterior(setup):
    cfg, planner, rollouts = setup
    changed, phases = rollouts.transitions(credit_goal=True)
    record = rollouts.record
    assert phases == ("goal", *record.phases) and torch.equal(changed[:, 1:], record.changed)
    goal_positions = torch.zeros(16, dtype=torch.bool)
    goal_positions[list(GOAL_POSITIONS)] = True
    assert (changed[:, 0] == goal_positions).all()
    with torch.no_grad():
        log_prob = transition_log_probs(planner, rollouts, credit_goal=True)
    assert torch.equal(log_prob[:, 1:], transition_log_probs(planner, rollouts).detach())
    # at T = 1 the goal step's log-probability is the joint goal posterior the decoder ranked the goal by
    per_row = rollouts.plans.goals.log_prob.repeat_interleave(cfg.rl.drafts_per_goal, dim=1).flatten()
    assert torch.allclose(log_prob[:, 0].sum(-1), per_row, atol=1e-6)
    assert (log_prob[:, 0, ~goal_positions] == 0).all()


def test_model_gradient_reaches_only_the_logits_of_changed_tokens(setup):
    cfg, planner, rollouts = setup
    record = rollouts.record
    captured = []

    def keep(module, args, output):
        output.retain_grad()
        captured.append(output)

    hook = planner.action_head.register_forward_hook(keep)
    try:
        for credit_edit, credit_goal in ((True, False), (False, False), (True, True)):
            captured.clear()
            planner.zero_grad(set_to_none=True)
            log_prob = transition_log_probs(planner, rollouts, credit_goal)
            credit = credited_transitions(*rollouts.transitions(credit_goal), credit_edit)
            adv = torch.linspace(-1, 1, log_prob.shape[0])
            clipped_objective(log_prob, log_prob.detach(), adv, credit, 0.2, log_prob.detach() - 0.1,
                              0.05).loss.backward()
            grad = captured[0].grad.view(*record.changed.shape, -1)  # (R, S, L, V): replay rows are row-major
            assert torch.equal(grad.abs().sum(-1) > 0, credit[:, -record.n_steps:])
            if credit_goal:  # the fully masked pass, one row per scene: only its goal positions
                reached = captured[1].grad.abs().sum(-1) > 0
                assert reached[:, list(GOAL_POSITIONS)].all() and reached.sum() == 2 * rollouts.n_scenes
    finally:
        hook.remove()
