"""AutoEdit's diagnostics on hand-wired planners and hand-made scores: the copy rate of a planner that copies its
input is 1 and of one that moves every token 0, over the visible non-goal positions only, and the outcome shares
count scenes."""

import numpy as np
import pytest
import torch

from pipeline.evaluation.editing import copy_rates, edit_outcomes
from pipeline.tokens import TrajectoryTokenizer
from tests.factories import SMALL_TOKENS, random_inputs
from tests.test_decode import identity_map, random_trajectory_tokens, shift_map, token_map_planner

TOK = TrajectoryTokenizer(SMALL_TOKENS)


def rates_of(target: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    planner = token_map_planner(target)
    cache = planner.encode_prompt(random_inputs(planner, tokens.shape[0]))
    return copy_rates(planner, cache, tokens, torch.Generator().manual_seed(0))


def test_the_copy_rate_of_a_copier_is_one_and_of_a_mover_zero():
    tokens = random_trajectory_tokens(TOK, 64)
    # a copier's argmax at a masked position is never the expert's token ([MASK] is -inf): counting masked
    # positions would bring its rate below 1
    assert torch.equal(rates_of(identity_map(TOK), tokens), torch.ones(64))
    assert torch.equal(rates_of(shift_map(TOK), tokens), torch.zeros(64))


def test_the_goal_positions_do_not_count():
    tokens = random_trajectory_tokens(TOK, 64)
    tokens[:, :14] = torch.where(tokens[:, :14] == 0, 1, tokens[:, :14])  # id 0 only at the goal's x
    tokens[:, 14] = 0
    target = identity_map(TOK)
    target[0] = 1  # a copier of everything but id 0
    assert torch.equal(rates_of(target, tokens), torch.ones(64))


def test_edit_outcomes_count_scenes_raised_lowered_and_kept():
    draft = np.array([0.5, 0.5, 0.7, 0.2, 0.9])
    edited = np.array([0.6, 0.5, 0.6, 0.2, 1.0])
    assert edit_outcomes(draft, edited) == pytest.approx({"better": 0.4, "worse": 0.2, "unchanged": 0.4})
    assert edit_outcomes(np.array([]), np.array([])) == {"better": 0.0, "worse": 0.0, "unchanged": 0.0}
