import math

import pytest
import torch

from pipeline.config import TokenConfig
from pipeline.tokens import GOAL_POSITIONS, TrajectoryTokenizer, headings_from_waypoints

# x bins [-1, 3) and y bins [-2, 2) at 0.5 m: 8 + 8 bins, [MASK] = 16.
SMALL = TokenConfig(x_min=-1.0, x_max=3.0, y_min=-2.0, y_max=2.0, resolution=0.5)


def test_vocabulary_layout():
    tok = TrajectoryTokenizer(SMALL)
    assert (tok.n_x, tok.n_y, tok.mask_id, tok.vocab_size) == (8, 8, 16, 17)
    default = TrajectoryTokenizer(TokenConfig())
    assert (default.n_x, default.n_y) == (544, 256)


def test_hand_computed_bins():
    tok = TrajectoryTokenizer(SMALL)
    xy = torch.zeros(8, 2)
    xy[0] = torch.tensor([0.3, -0.1])  # x bin floor(1.3 / 0.5) = 2, y bin floor(1.9 / 0.5) = 3
    xy[1] = torch.tensor([-1.0, 1.99])  # lower edges are inside: x bin 0, y bin 7
    out = tok.tokenize(xy)
    assert out.tokens[:4].tolist() == [2, 8 + 3, 0, 8 + 7]
    centres = tok.detokenize(out.tokens)
    assert centres[0].tolist() == pytest.approx([0.25, -0.25])
    assert centres[1].tolist() == pytest.approx([-0.75, 1.75])
    assert out.n_clamped == 0


def test_round_trip_within_half_a_bin():
    tok = TrajectoryTokenizer(TokenConfig())
    g = torch.Generator().manual_seed(0)
    lo = torch.tensor([tok.x_min, tok.y_min])
    hi = torch.tensor([tok.x_max, tok.y_max])
    xy = lo + (hi - lo) * torch.rand(500, 8, 2, generator=g, dtype=torch.float64) * (1 - 1e-9)
    out = tok.tokenize(xy)
    assert out.n_clamped == 0
    err = (tok.detokenize(out.tokens).double() - xy).abs()
    assert float(err.max()) <= tok.resolution / 2 + 1e-4  # float32 centres at up to 130 m


def test_out_of_range_clamps_and_is_counted():
    tok = TrajectoryTokenizer(SMALL)
    xy = torch.zeros(2, 8, 2)
    xy[0, 3] = torch.tensor([10.0, 0.0])  # x beyond x_max
    xy[0, 5] = torch.tensor([-5.0, -9.0])  # both below
    xy[1, 7] = torch.tensor([3.0, 2.0])  # the upper edges themselves are outside [lo, hi)
    out = tok.tokenize(xy)
    expected = torch.zeros(2, 16, dtype=torch.bool)
    expected[0, [6, 10, 11]] = True
    expected[1, [14, 15]] = True
    assert torch.equal(out.clamped, expected)
    assert out.n_clamped == 5
    assert out.tokens[0, 6] == tok.n_x - 1 and out.tokens[0, 10] == 0 and out.tokens[0, 11] == tok.n_x
    assert out.tokens[1, 14] == tok.n_x - 1 and out.tokens[1, 15] == tok.n_x + tok.n_y - 1


def test_position_vocab_mask():
    tok = TrajectoryTokenizer(SMALL)
    m = tok.position_vocab_mask()
    assert m.shape == (16, 17)
    for pos in range(16):
        valid = set(torch.nonzero(m[pos]).flatten().tolist())
        assert valid == (set(range(8)) if pos % 2 == 0 else set(range(8, 16)))


def test_detokenize_rejects_mask_and_wrong_axis():
    tok = TrajectoryTokenizer(SMALL)
    good = tok.tokenize(torch.zeros(8, 2)).tokens
    with_mask = good.clone()
    with_mask[4] = tok.mask_id
    with pytest.raises(ValueError, match="MASK"):
        tok.detokenize(with_mask)
    swapped = good.clone()
    swapped[0] = good[1]  # a y id at an x position
    with pytest.raises(ValueError):
        tok.detokenize(swapped)


def test_range_must_be_whole_bins():
    with pytest.raises(ValueError, match="tokens.x_min/x_max"):
        TrajectoryTokenizer(TokenConfig(x_min=0.0, x_max=10.1, resolution=0.25))
    with pytest.raises(ValueError, match="tokens.y_max"):
        TrajectoryTokenizer(TokenConfig(y_min=1.0, y_max=1.0))


def test_headings_from_neighbouring_waypoints():
    # Origin, then z1 ... z8; heading i is the chord z_{i-1} -> z_{i+1}, the last z7 -> z8.
    xy = torch.tensor([[1.0, 1.0], [1.0, 2.0], [1.0, 2.0], [0.0, 2.0], [0, 2], [0, 2], [0, 2], [0, 2]])
    h = headings_from_waypoints(xy)
    assert h.tolist() == pytest.approx([math.atan2(2, 1), math.pi / 2, math.pi, math.pi] + [math.pi] * 4)
    # A stopped ego keeps heading 0 (its own heading at t0) until it moves.
    still = torch.zeros(8, 2)
    still[5:] = torch.tensor([[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]])
    assert headings_from_waypoints(still).tolist() == pytest.approx([0.0] * 4 + [math.pi / 2] * 4)


def test_headings_are_the_tangents_of_a_uniform_arc():
    # Waypoints every 0.1 rad on a circle of radius 20 m through the origin, tangent to the ego's heading there:
    # the tangent at angle phi is phi, which central chords recover exactly (the last, one-sided, lags 0.05).
    phi = 0.1 * torch.arange(1, 9, dtype=torch.float64)
    xy = torch.stack([20 * phi.sin(), 20 * (1 - phi.cos())], dim=-1)
    h = headings_from_waypoints(xy)
    assert h[:-1].tolist() == pytest.approx(phi[:-1].tolist(), abs=1e-12)
    assert float(h[-1]) == pytest.approx(0.75, abs=1e-12)


def test_to_poses_adds_heading():
    tok = TrajectoryTokenizer(SMALL)
    xy = torch.stack([torch.linspace(0.25, 2.25, 8), torch.zeros(8) + 0.25], dim=-1)
    poses = tok.to_poses(tok.tokenize(xy).tokens)
    assert poses.shape == (8, 3)
    centres = tok.detokenize(tok.tokenize(xy).tokens).double()
    first = math.atan2(float(centres[1, 1]), float(centres[1, 0]))  # chord origin -> z2
    assert poses[:, 2].tolist() == pytest.approx([first] + [0.0] * 7, abs=1e-6)


def test_axis_log_probs_and_goal_posterior():
    tok = TrajectoryTokenizer(SMALL)
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(3, 16, tok.vocab_size, generator=g)
    logits = logits.masked_fill(~tok.position_vocab_mask(), float("-inf"))
    lx, ly = tok.axis_log_probs(logits)
    assert lx.shape == (3, 8, 8) and ly.shape == (3, 8, 8)
    assert torch.allclose(lx.exp().sum(-1), torch.ones(3, 8))
    goal = tok.goal_log_posterior(logits).exp()
    px = torch.softmax(logits[:, GOAL_POSITIONS[0], : tok.n_x], -1)
    py = torch.softmax(logits[:, GOAL_POSITIONS[1], tok.n_x : tok.n_x + tok.n_y], -1)
    assert torch.allclose(goal, px[:, :, None] * py[:, None, :], atol=1e-7)
    assert torch.allclose(goal.sum((1, 2)), torch.ones(3))
