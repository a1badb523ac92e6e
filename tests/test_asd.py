"""Alternating Step Decode: the carried plan by hand (shift, translation, rotation), its tokens with the goal
masked, the lite-step decode (goal committed in one step, never edited afterwards, no mask left, a no-op
correction when the model agrees), and which frames of a stream run lite."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from pipeline.decode.asd import carry_plan, lite_plan, lite_tokens
from pipeline.tokens import GOAL_POSITIONS
from tests.factories import GREEDY, random_inputs, small_planner


def test_carrying_a_plan_shifts_it_one_step_and_moves_it_into_the_current_frame():
    plan = torch.stack([torch.arange(1.0, 9.0), torch.zeros(8)], dim=-1)[None]  # 1 m per step straight ahead
    # the ego drove 1 m forward: the previous ego pose is 1 m behind the current one
    moved = carry_plan(plan, torch.tensor([[-1.0, 0.0, 0.0]]))
    assert torch.allclose(moved[0], torch.stack([torch.arange(1.0, 8.0), torch.zeros(7)], dim=-1))
    # the ego turned a quarter left on the spot: what was ahead of it is now on its right
    turned = carry_plan(plan, torch.tensor([[0.0, 0.0, -math.pi / 2]]))
    assert torch.allclose(turned[0], torch.stack([torch.zeros(7), -torch.arange(2.0, 9.0)], dim=-1), atol=1e-6)
    both = carry_plan(torch.tensor([[[0.0, 0.0], [1.0, 2.0]] + [[0.0, 0.0]] * 6]), torch.tensor([[3.0, -1.0, math.pi]]))
    assert torch.allclose(both[0, 0], torch.tensor([2.0, -3.0]), atol=1e-6)  # (3 - 1, -1 - 2)


def test_lite_tokens_are_the_carried_waypoints_with_the_goal_masked():
    planner = small_planner()
    tok = planner.tokenizer
    carried = torch.tensor([[[0.3 * k, 0.1 * k] for k in range(1, 8)]])
    tokens = lite_tokens(tok, carried)
    assert torch.equal(tokens[0, :14], tok.tokenize(torch.cat([carried, carried[:, -1:]], 1)).tokens[0, :14])
    assert tokens[0, GOAL_POSITIONS[0]] == tokens[0, GOAL_POSITIONS[1]] == tok.mask_id


def test_the_lite_step_commits_the_goal_first_and_leaves_it_to_autoedit_untouched():
    planner = small_planner()
    cache = planner.encode_prompt(random_inputs(planner, 5))
    carried = torch.rand(5, 7, 2) * torch.tensor([6.0, 2.0]) + torch.tensor([-1.0, -1.0])
    rollout = lite_plan(planner, cache, carried, replace(GREEDY, lite_k_edit=2))
    assert rollout.phases == ("draft", "edit", "edit")
    start, after_draft, final = rollout.states[:, 0], rollout.states[:, 1], rollout.final
    goal = list(GOAL_POSITIONS)
    assert (start[:, goal] == planner.tokenizer.mask_id).all() and (final != planner.tokenizer.mask_id).all()
    assert torch.equal(rollout.changed[:, 0].nonzero()[:, 1].unique(), torch.tensor(goal))  # the draft step: goal only
    assert torch.equal(final[:, goal], after_draft[:, goal]) and not rollout.changed[:, 1:, goal].any()
    planner.tokenizer.detokenize(final)  # every token a valid coordinate bin


def test_a_lite_step_with_a_sure_model_keeps_the_carried_plan():
    planner = small_planner()
    cache = planner.encode_prompt(random_inputs(planner, 3))
    carried = torch.rand(3, 7, 2)
    sure = replace(GREEDY, edit_threshold=0.0, lite_k_edit=2)  # nothing is low-confidence: AutoEdit commits nothing
    rollout = lite_plan(planner, cache, carried, sure)
    assert torch.equal(rollout.final[:, :14], lite_tokens(planner.tokenizer, carried)[:, :14])
    with pytest.raises(ValueError, match="eval"):
        lite_plan(small_planner().train(), cache, carried, GREEDY)


def test_a_plan_on_a_circle_carried_one_step_is_the_same_circle_seen_from_half_a_second_on():
    radius, w = 30.0, 0.2  # metres, rad/s

    def arc(t):  # poses along the circle in the frame of the pose at t = 0
        return torch.stack([radius * torch.sin(w * t), radius * (1 - torch.cos(w * t)), w * t], dim=-1)

    t = 0.5 * torch.arange(1, 10, dtype=torch.float64)
    previous_plan = arc(t[:8])[:, :2][None]  # t = 0.5 ... 4.0 s, seen at t = 0
    now = arc(t[:1])[0]  # the ego at t = 0.5 s, in the t = 0 frame
    c, s = torch.cos(now[2]), torch.sin(now[2])
    to_now = lambda p: torch.stack([c * (p[..., 0] - now[0]) + s * (p[..., 1] - now[1]),  # noqa: E731
                                    -s * (p[..., 0] - now[0]) + c * (p[..., 1] - now[1])], dim=-1)
    origin = torch.zeros(1, 2, dtype=torch.float64)
    previous_pose = torch.cat([to_now(origin), -now[2:].reshape(1, 1)], dim=-1)  # the t = 0 pose from t = 0.5 s
    carried = carry_plan(previous_plan, previous_pose)
    assert torch.allclose(carried[0], to_now(arc(t[1:8])[:, :2]), atol=1e-9)
