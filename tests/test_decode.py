"""Decision - draft - reflect decoding: NMS, goal proposal, drafting, AutoEdit, the batched loop and its record."""

import math

import pytest
import torch

from pipeline.config import DecodeConfig
from pipeline.decode import nms, plan, propose_goals, replay_log_probs, run_steps
from pipeline.decode.autoedit import autoedit_steps
from pipeline.decode.draft import DRAFT_POSITIONS, draft_steps, initial_tokens, unmask_schedule
from pipeline.decode.policy import Sampling, choose_tokens
from pipeline.model.inputs import PlannerInputs
from pipeline.model.planner import Planner
from pipeline.tokens import ACTION_TOKENS, GOAL_POSITIONS, TrajectoryTokenizer
from tests.factories import GREEDY, SMALL_TOKENS, random_inputs, small_planner

SAMPLED = DecodeConfig(n_goals=3, top_k=24, nms_radius_m=1.2, s_draft=4, k_edit=3, edit_threshold=0.9,
                       temperature=1.5, greedy=False)


def random_trajectory_tokens(tok: TrajectoryTokenizer, r: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randint(0, tok.n_x, (r, 8), generator=g) + tok.x_offset
    y = torch.randint(0, tok.n_y, (r, 8), generator=g) + tok.y_offset
    return torch.stack([x, y], -1).flatten(1)


def token_map_planner(target: torch.Tensor, scale: float = 0.5) -> Planner:
    """A real Planner whose action logits are fixed by construction: at every position, input token v gives
    target[v] the logit scale * sqrt(d) and every other id 0 (attention and FFN outputs zeroed, so each action
    position's state is its own one-hot embedding, which the head reads out as target's row). At the default
    scale the predicted token is the argmax but with p ~ 0.5, below any usual edit threshold."""
    planner = small_planner(coordinate_frequencies=0, coordinate_peak=False)
    tok, d = planner.tokenizer, planner.spec.d_model
    assert tok.vocab_size <= d
    with torch.no_grad():
        for block in planner.blocks:
            block.attn.out.weight.zero_()
            block.action_ffn.down.weight.zero_()
        planner.pos_emb.zero_()
        planner.action_emb.weight.zero_()
        planner.action_emb.weight[:, : tok.vocab_size] = torch.eye(tok.vocab_size)
        head = torch.zeros(tok.vocab_size, d)
        head[target, torch.arange(tok.vocab_size)] = scale  # logit scale * sqrt(d) after the final RMSNorm
        planner.action_head.weight.copy_(head)
    return planner


def identity_map(tok: TrajectoryTokenizer) -> torch.Tensor:
    return torch.arange(tok.vocab_size)


def shift_map(tok: TrajectoryTokenizer) -> torch.Tensor:
    """Every x bin -> the next x bin, every y bin -> the next y bin (cyclically within its axis)."""
    target = torch.arange(tok.vocab_size)
    target[: tok.n_x] = (torch.arange(tok.n_x) + 1) % tok.n_x + tok.x_offset
    target[tok.n_x : tok.n_x + tok.n_y] = (torch.arange(tok.n_y) + 1) % tok.n_y + tok.y_offset
    return target


# --- NMS and goals -------------------------------------------------------------------------------------------


def brute_force_nms(xy, scores, n_keep, radius):
    """The textbook loop: visit by descending score, keep what is at least `radius` from everything kept."""
    order = sorted(range(len(scores)), key=lambda i: -float(scores[i]))
    kept = []
    for i in order:
        if len(kept) == n_keep:
            break
        if all(math.dist(xy[i].tolist(), xy[j].tolist()) >= radius for j in kept):
            kept.append(i)
    return kept


def test_nms_hand_case():
    xy = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 0.5]]])
    scores = torch.tensor([[4.0, 3.0, 2.0, 1.0]])
    kept, valid = nms(xy, scores, 3, 1.2)
    # (1, 0) and (0, 0.5) are within 1.2 m of (0, 0); (2, 0) is 2 m away
    assert kept[0, :2].tolist() == [0, 2] and valid[0].tolist() == [True, True, False]
    kept, valid = nms(xy, scores, 4, 0.0)  # radius 0: nothing is suppressed, plain top-n
    assert kept[0].tolist() == [0, 1, 2, 3] and valid.all()


@pytest.mark.parametrize("radius", [0.0, 0.3, 1.2, 2.5, 10.0])
def test_nms_matches_brute_force(radius):
    g = torch.Generator().manual_seed(int(radius * 10))
    b, k, n_keep = 5, 40, 6
    xy = torch.rand(b, k, 2, generator=g) * 6
    scores = torch.randn(b, k, generator=g)
    kept, valid = nms(xy, scores, n_keep, radius)
    for i in range(b):
        expected = brute_force_nms(xy[i], scores[i], n_keep, radius)
        assert kept[i, : len(expected)].tolist() == expected
        assert valid[i].tolist() == [j < len(expected) for j in range(n_keep)]


def test_greedy_goals_are_brute_force_nms_over_the_top_k_cells():
    tok = TrajectoryTokenizer(SMALL_TOKENS)
    g = torch.Generator().manual_seed(1)
    log_post = torch.log_softmax(torch.randn(4, tok.n_x * tok.n_y, generator=g) * 3, -1).view(4, tok.n_x, tok.n_y)
    goals = propose_goals(log_post, tok, n_goals=5, top_k=30, nms_radius_m=1.2, sampling=Sampling())
    xs, ys = tok.x_centres().float(), tok.y_centres().float()
    for i in range(4):
        flat = log_post[i].flatten()
        pool = flat.topk(30).indices
        pool_xy = torch.stack([xs[pool // tok.n_y], ys[pool % tok.n_y]], -1)
        expected = [int(pool[j]) for j in brute_force_nms(pool_xy, flat[pool], 5, 1.2)]
        n = len(expected)
        assert goals.valid[i].tolist() == [j < n for j in range(5)]
        cells = (goals.tokens[i, :n, 0] - tok.x_offset) * tok.n_y + goals.tokens[i, :n, 1] - tok.y_offset
        assert cells.tolist() == expected  # greedy NMS keeps in confidence order
        assert torch.allclose(goals.log_prob[i, :n], flat[expected])
        assert torch.allclose(goals.xy[i, :n], torch.stack([xs[cells // tok.n_y], ys[cells % tok.n_y]], -1))


def test_sampled_goals_are_distinct_confident_first_and_reproducible():
    tok = TrajectoryTokenizer(SMALL_TOKENS)
    g = torch.Generator().manual_seed(2)
    log_post = torch.log_softmax(torch.randn(6, tok.n_x * tok.n_y, generator=g), -1).view(6, tok.n_x, tok.n_y)
    runs = [propose_goals(log_post, tok, 4, 64, 1.2, Sampling(greedy=False, temperature=2.0,
                                                              generator=torch.Generator().manual_seed(7)))
            for _ in range(2)]
    assert torch.equal(runs[0].tokens, runs[1].tokens) and torch.equal(runs[0].valid, runs[1].valid)
    goals = runs[0]
    assert goals.valid.all()
    assert (goals.log_prob[:, :-1] >= goals.log_prob[:, 1:]).all()
    d = torch.cdist(goals.xy, goals.xy) + torch.eye(4) * 100
    assert (d >= 1.2).all()
    pool = log_post.flatten(1).topk(64).values[:, -1:]
    assert (goals.log_prob >= pool - 1e-6).all()  # every goal comes from the top-k pool


def test_a_pool_that_runs_out_leaves_invalid_slots_holding_goal_zero():
    tok = TrajectoryTokenizer(SMALL_TOKENS)
    log_post = torch.full((1, tok.n_x, tok.n_y), -50.0)
    log_post[0, 5:7, 3:5] = torch.tensor([[-0.1, -0.2], [-0.3, -0.4]])  # a 0.5 m square: one survives 1.2 m NMS
    goals = propose_goals(log_post, tok, n_goals=3, top_k=4, nms_radius_m=1.2, sampling=Sampling())
    assert goals.valid[0].tolist() == [True, False, False]
    assert (goals.tokens[0] == torch.tensor([5 + tok.x_offset, 3 + tok.y_offset])).all()


def test_goal_settings_are_checked():
    tok = TrajectoryTokenizer(SMALL_TOKENS)
    log_post = torch.zeros(1, tok.n_x, tok.n_y)
    with pytest.raises(ValueError, match="decode.top_k"):
        propose_goals(log_post, tok, 5, 4, 1.2, Sampling())
    with pytest.raises(ValueError, match="decode.nms_radius_m"):
        propose_goals(log_post, tok, 1, 4, -1.0, Sampling())
    with pytest.raises(ValueError, match="decode.temperature"):
        Sampling(temperature=0.0)


# --- the token policy ----------------------------------------------------------------------------------------


def test_sampling_draws_from_the_tempered_softmax():
    logits = torch.tensor([2.0, 1.0, 0.0, float("-inf")]).expand(40000, 1, 4)
    t = 2.0
    choice = choose_tokens(logits, Sampling(greedy=False, temperature=t, generator=torch.Generator().manual_seed(0)))
    freq = torch.bincount(choice.tokens.flatten(), minlength=4).float() / 40000
    expected = torch.softmax(logits[0, 0] / t, -1)
    assert freq[3] == 0  # a -inf id is never drawn
    assert torch.allclose(freq, expected, atol=0.01)
    assert torch.allclose(choice.log_prob[:, 0], expected.log()[choice.tokens[:, 0]])
    assert torch.allclose(choice.confidence[:, 0], torch.log_softmax(logits[0, 0], -1)[choice.tokens[:, 0]])


# --- drafting ------------------------------------------------------------------------------------------------


def test_unmask_schedule():
    assert unmask_schedule(14, 3) == [5, 5, 4]
    assert unmask_schedule(14, 14) == [1] * 14
    assert unmask_schedule(14, 1) == [14]
    for bad in (0, 15):
        with pytest.raises(ValueError, match="decode.s_draft"):
            unmask_schedule(14, bad)


@pytest.mark.parametrize("s_draft", [1, 3, 5, 14])
def test_drafting_fills_every_mask_in_exactly_s_draft_steps(s_draft):
    planner = small_planner()
    tok = planner.tokenizer
    cache = planner.encode_prompt(random_inputs(planner, 3))
    goal = random_trajectory_tokens(tok, 3)[:, list(GOAL_POSITIONS)]
    x0 = initial_tokens(goal, tok.mask_id)
    with torch.no_grad():
        rollout = run_steps(planner, cache, x0, draft_steps(s_draft, tok.mask_id, Sampling()), 1.0)
    masks = (rollout.states == tok.mask_id).sum(-1)  # (R, S + 1)
    schedule = unmask_schedule(DRAFT_POSITIONS, s_draft)
    remaining = [DRAFT_POSITIONS - sum(schedule[:i]) for i in range(s_draft + 1)]
    assert (masks == torch.tensor(remaining)).all()
    assert remaining[-1] == 0 and rollout.n_steps == s_draft and rollout.phases == ("draft",) * s_draft
    assert (rollout.states[:, :, list(GOAL_POSITIONS)] == goal[:, None]).all()
    assert (rollout.changed.sum(-1) == torch.tensor(schedule)).all()
    # each step commits only masked positions, and among them the most confident ones
    for s in range(s_draft):
        before, after = rollout.states[:, s], rollout.states[:, s + 1]
        assert (before[rollout.changed[:, s]] == tok.mask_id).all()
        with torch.no_grad():
            logp = torch.log_softmax(planner.action_logits(cache, before), -1)
        conf = logp.max(-1).values.masked_fill(before != tok.mask_id, float("-inf"))
        top = conf.topk(schedule[s], dim=1).values[:, -1:]
        assert (conf[rollout.changed[:, s]].view(3, -1) >= top).all()
        assert (after[rollout.changed[:, s]] == logp.argmax(-1)[rollout.changed[:, s]]).all()
    tok.detokenize(rollout.final)  # every position holds a bin of its own axis


# --- AutoEdit ------------------------------------------------------------------------------------------------


def test_autoedit_is_a_no_op_when_the_model_agrees_with_the_tokens():
    planner = token_map_planner(identity_map(TrajectoryTokenizer(SMALL_TOKENS)))
    tok = planner.tokenizer
    cache = planner.encode_prompt(random_inputs(planner, 4))
    x = random_trajectory_tokens(tok, 4)
    with torch.no_grad():
        p_current = torch.softmax(planner.action_logits(cache, x), -1).gather(-1, x[..., None])
    assert (p_current < 0.9).all()  # every token is "low confidence": only agreement keeps it
    for threshold in (0.9, 1.0):
        with torch.no_grad():
            rollout = run_steps(planner, cache, x, autoedit_steps(3, threshold, Sampling()), 1.0)
        assert torch.equal(rollout.final, x) and not rollout.changed.any()
        # every non-goal position was put to the policy, which kept its token: decisions, not changes
        assert rollout.decided[:, :, :14].all() and not rollout.decided[:, :, 14:].any()


def test_autoedit_rewrites_low_confidence_tokens_but_never_the_goal_or_to_mask():
    tok = TrajectoryTokenizer(SMALL_TOKENS)
    target = shift_map(tok)
    planner = token_map_planner(target)
    cache = planner.encode_prompt(random_inputs(planner, 4))
    x = random_trajectory_tokens(tok, 4, seed=3)
    k = 3
    with torch.no_grad():
        rollout = run_steps(planner, cache, x, autoedit_steps(k, 0.9, Sampling()), 1.0)
    expected = x.clone()
    editable = torch.ones(ACTION_TOKENS, dtype=torch.bool)
    editable[list(GOAL_POSITIONS)] = False
    for _ in range(k):  # hand-computed: every non-goal token moves one bin per round, the goal stays
        expected[:, editable] = target[expected[:, editable]]
    assert torch.equal(rollout.final, expected)
    assert (rollout.states[:, :, list(GOAL_POSITIONS)] == x[:, None, list(GOAL_POSITIONS)]).all()
    assert not (rollout.states == tok.mask_id).any()
    assert (rollout.changed[:, :, editable]).all() and not rollout.changed[:, :, ~editable].any()
    # threshold 0: no token is ever confident-enough-to-edit below p = 0, so nothing changes
    with torch.no_grad():
        frozen = run_steps(planner, cache, x, autoedit_steps(k, 0.0, Sampling()), 1.0)
    assert torch.equal(frozen.final, x)


def test_autoedit_settings_are_checked():
    with pytest.raises(ValueError, match="decode.edit_threshold"):
        autoedit_steps(2, 1.5, Sampling())
    with pytest.raises(ValueError, match="decode.k_edit"):
        autoedit_steps(-1, 0.5, Sampling())


# --- the batched loop ----------------------------------------------------------------------------------------


def test_plan_rows_goals_and_phases():
    planner = small_planner()
    tok = planner.tokenizer
    plans = plan(planner, random_inputs(planner, 2), GREEDY, drafts_per_goal=2)
    b, g, i = 2, GREEDY.n_goals, 2
    assert plans.final_tokens.shape == (b, g, i, ACTION_TOKENS)
    assert torch.equal(plans.rows, torch.arange(b).repeat_interleave(g * i))
    assert (plans.final_tokens[..., list(GOAL_POSITIONS)] == plans.goals.tokens[:, :, None]).all()
    assert plans.rollout.phases == ("draft",) * GREEDY.s_draft + ("edit",) * GREEDY.k_edit
    assert torch.equal(plans.rollout.in_phase("edit"), torch.tensor([False] * 3 + [True] * 2))
    assert torch.equal(plans.rollout.drafted, plans.rollout.states[:, GREEDY.s_draft])
    assert not (plans.drafted_tokens == tok.mask_id).any()
    # greedy: both drafts of a goal are the same
    assert torch.equal(plans.final_tokens[:, :, 0], plans.final_tokens[:, :, 1])


def test_the_record_is_consistent_and_replays_to_the_same_log_probs():
    planner = small_planner()
    inputs = random_inputs(planner, 3)
    plans = plan(planner, inputs, SAMPLED, drafts_per_goal=2, generator=torch.Generator().manual_seed(0))
    r = plans.rollout
    assert torch.equal(r.changed, r.states[:, 1:] != r.states[:, :-1])
    assert r.changed[:, r.in_phase("edit")].any()  # the sampled editor did rewrite something
    draft, edit = r.in_phase("draft"), r.in_phase("edit")
    assert torch.equal(r.decided[:, draft], r.changed[:, draft])  # drafting decides what it unmasks
    assert (r.decided | ~r.changed).all() and (r.decided[:, edit] & ~r.changed[:, edit]).any()  # kept decisions
    assert not r.decided[:, :, list(GOAL_POSITIONS)].any()
    assert (r.log_probs[~r.decided] == 0).all() and (r.log_probs[r.decided] < 0).all()
    cache = planner.encode_prompt(inputs)
    with torch.no_grad():
        replayed = replay_log_probs(planner, cache, r, plans.rows)
    assert torch.allclose(replayed, r.log_probs, atol=1e-5)  # the RL ratio starts at exactly 1
    # and under another temperature they differ
    with torch.no_grad():
        other = replay_log_probs(planner, cache, r, plans.rows, temperature=1.0)
    assert not torch.allclose(other, r.log_probs, atol=1e-3)


def test_same_seed_same_plans():
    planner = small_planner()
    inputs = random_inputs(planner, 3)
    runs = [plan(planner, inputs, SAMPLED, drafts_per_goal=2, generator=torch.Generator().manual_seed(5))
            for _ in range(2)]
    assert torch.equal(runs[0].rollout.states, runs[1].rollout.states)
    assert torch.equal(runs[0].rollout.log_probs, runs[1].rollout.log_probs)
    assert torch.equal(runs[0].goals.tokens, runs[1].goals.tokens)


def test_sampling_at_a_vanishing_temperature_is_greedy():
    planner = small_planner()
    inputs = random_inputs(planner, 2)
    greedy = plan(planner, inputs, GREEDY)
    cold = DecodeConfig(**{**GREEDY.__dict__, "greedy": False, "temperature": 1e-6})
    sampled = plan(planner, inputs, cold, generator=torch.Generator().manual_seed(0))
    assert torch.equal(greedy.rollout.states, sampled.rollout.states)


def test_batched_plans_equal_per_scene_plans():
    planner = small_planner().to(torch.float64)  # no float32 near-ties between batch shapes
    inputs = random_inputs(planner, 4)
    batched = plan(planner, inputs, GREEDY, drafts_per_goal=2)
    for i in range(4):
        one = PlannerInputs(inputs.cameras[i : i + 1], inputs.instruction[i : i + 1], inputs.ego[i : i + 1])
        alone = plan(planner, one, GREEDY, drafts_per_goal=2)
        assert torch.equal(alone.final_tokens[0], batched.final_tokens[i])
        assert torch.equal(alone.drafted_tokens[0], batched.drafted_tokens[i])
        assert torch.equal(alone.goals.tokens[0], batched.goals.tokens[i])


def test_plan_needs_eval_mode_and_checks_settings():
    planner = small_planner()
    inputs = random_inputs(planner, 1)
    with pytest.raises(ValueError, match="eval"):
        plan(planner.train(), inputs, GREEDY)
    planner.eval()
    with pytest.raises(ValueError, match="decode.s_draft"):
        plan(planner, inputs, DecodeConfig(s_draft=0))
    with pytest.raises(ValueError, match="drafts_per_goal"):
        plan(planner, inputs, GREEDY, drafts_per_goal=0)
