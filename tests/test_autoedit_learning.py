"""AutoEdit as a learned behaviour, on small planners trained for a few hundred steps:

- on a fixed set of driving frames, the default objective makes an editor that rewrites tokens of perturbed drafts
  and of its own sampled drafts and moves them towards the expert (ADE down);
- on trajectories the prompt says nothing about, the paper's form (L_DLM on every position) learns to copy every
  visible token, which makes a greedy draft a fixed point of greedy editing, and the default does not.

The hand-wired token-map tests in test_decode.py check the commit rule; these check what training produces.
"""

import pytest
import torch

from pipeline.config import LossConfig
from pipeline.decode import run_steps
from pipeline.decode.autoedit import autoedit_steps
from pipeline.decode.draft import draft_steps, initial_tokens
from pipeline.decode.policy import Sampling
from pipeline.evaluation.editing import copy_rates
from pipeline.losses import SupervisedObjective, SupervisedTargets, scatter_tokens
from pipeline.model.inputs import inputs_from_samples
from pipeline.model.planner import Planner
from pipeline.targets import TargetBuilder
from pipeline.tokens import GOAL_POSITIONS, TrajectoryTokenizer
from tests.factories import ROAD_TOKENS, SMALL_MODEL, driving_sample, random_inputs

STEPS, FRAMES, ROUNDS = 300, 12, 3


@pytest.fixture(scope="module")
def editor():
    """The small planner after STEPS full-batch Adam steps of the default L_sup on driving_sample 0 ... FRAMES-1;
    -> (planner, its prompt cache of those frames, their targets)."""
    torch.manual_seed(0)
    tok = TrajectoryTokenizer(ROAD_TOKENS)
    planner = Planner(SMALL_MODEL.spec(), tok)
    samples = [driving_sample(i) for i in range(FRAMES)]
    inputs = inputs_from_samples(samples, planner.spec)
    cfg = LossConfig()
    targets = TargetBuilder(tok, cfg)(samples)
    objective = SupervisedObjective(tok, cfg, planner.spec)
    opt = torch.optim.Adam(planner.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    planner.train()
    for _ in range(STEPS):
        loss = objective(planner, inputs, targets, g)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    planner.eval()
    with torch.no_grad():
        return planner, planner.encode_prompt(inputs), targets


def ade(tok: TrajectoryTokenizer, tokens: torch.Tensor, expert_xy: torch.Tensor) -> float:
    return float(torch.linalg.vector_norm(tok.detokenize(tokens) - expert_xy, dim=-1).mean())


def greedy_edit(planner: Planner, cache, tokens: torch.Tensor):
    with torch.no_grad():
        return run_steps(planner, cache, tokens, autoedit_steps(ROUNDS, 0.9, Sampling()), 1.0)


def test_the_trained_editor_repairs_scattered_drafts_towards_the_expert(editor):
    planner, cache, targets = editor
    tok = planner.tokenizer
    drafts = scatter_tokens(targets.tokens, 0.5, 2.0, tok, torch.Generator().manual_seed(7))
    rollout = greedy_edit(planner, cache, drafts)
    assert int(rollout.changed.sum()) >= FRAMES  # at least a token per frame
    assert (rollout.final[:, list(GOAL_POSITIONS)] == drafts[:, list(GOAL_POSITIONS)]).all()
    before, after = ade(tok, drafts, targets.expert_xy), ade(tok, rollout.final, targets.expert_xy)
    assert after < 0.5 * before, (before, after)


def test_the_trained_editor_rewrites_its_own_sampled_drafts_towards_the_expert(editor):
    planner, cache, targets = editor
    tok = planner.tokenizer
    start = initial_tokens(targets.tokens[:, list(GOAL_POSITIONS)], tok.mask_id)  # the goal given, as at inference
    hot = Sampling(greedy=False, temperature=2.0, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        drafts = run_steps(planner, cache, start, draft_steps(3, tok.mask_id, hot), 2.0).final
    rollout = greedy_edit(planner, cache, drafts)
    edited = (rollout.final != drafts).any(1)
    assert int(edited.sum()) >= 3  # the model rewrites its own drafts on several frames
    before, after = ade(tok, drafts, targets.expert_xy), ade(tok, rollout.final, targets.expert_xy)
    assert after < before, (before, after)


def arcs(n: int, g: torch.Generator) -> torch.Tensor:
    """(n, 8, 2) constant-speed arcs from the origin at 2-8 m/s, curvature within +-0.04 / m, drawn from g."""
    speed = 2 + 6 * torch.rand(n, 1, generator=g)
    curvature = 0.08 * (torch.rand(n, 1, generator=g) - 0.5)
    s = speed * 0.5 * torch.arange(1, 9)
    return torch.stack([torch.sin(curvature * s) / curvature, (1 - torch.cos(curvature * s)) / curvature], -1)


def copy_rate_after_training(cfg: LossConfig, steps: int = 300) -> float:
    """Train the small planner on fresh random arcs with random prompts (nothing in the prompt predicts the arc),
    then measure its copy rate on new ones."""
    torch.manual_seed(0)
    tok = TrajectoryTokenizer(ROAD_TOKENS)
    planner = Planner(SMALL_MODEL.spec(), tok)
    objective = SupervisedObjective(tok, cfg, planner.spec)
    opt = torch.optim.Adam(planner.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    planner.train()
    for step in range(steps):
        xy = arcs(32, g)
        tokenized = tok.tokenize(xy)
        targets = SupervisedTargets(xy, tokenized.tokens, tokenized.clamped, None, None)
        loss = objective(planner, random_inputs(planner, 32, seed=step), targets, g)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    planner.eval()
    tokens = tok.tokenize(arcs(256, torch.Generator().manual_seed(99))).tokens
    with torch.no_grad():
        cache = planner.encode_prompt(random_inputs(planner, 256, seed=10_000))
        return float(copy_rates(planner, cache, tokens, torch.Generator().manual_seed(0)).mean())


def test_the_papers_form_learns_to_copy_what_it_sees_and_the_default_does_not():
    paper = LossConfig(use_field=False, dlm_positions="all", sap_goal="perturbed", sap_scatter=0.0, lambda_self=0.0)
    assert copy_rate_after_training(paper) > 0.97  # every visible token returned as it was: nothing to edit
    assert copy_rate_after_training(LossConfig(use_field=False)) < 0.9
