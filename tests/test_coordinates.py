"""Coordinate-aware action embedding and head (pipeline.model.coordinates)."""

import math

import pytest
import torch
import torch.nn.functional as F

from pipeline.config import TokenConfig
from pipeline.model.coordinates import CoordinateEmbedding, CoordinateHead, coordinate_features
from pipeline.tokens import TrajectoryTokenizer

TOK = TrajectoryTokenizer(TokenConfig(x_min=-2.0, x_max=30.0, y_min=-4.0, y_max=4.0, resolution=0.25))


def test_features_lie_on_their_axis_and_mask_has_none():
    feats = coordinate_features(TOK, 8)
    assert feats.shape == (TOK.vocab_size, 32)
    x_rows, y_rows = feats[: TOK.n_x], feats[TOK.n_x : TOK.n_x + TOK.n_y]
    assert torch.count_nonzero(x_rows[:, 16:]) == 0 and torch.count_nonzero(y_rows[:, :16]) == 0
    assert torch.count_nonzero(feats[TOK.mask_id]) == 0
    # sin^2 + cos^2 = 1 per frequency: every coordinate id has the same norm, so no bin is favoured.
    torch.testing.assert_close(x_rows.norm(dim=1), torch.full((TOK.n_x,), 8**0.5))


def test_feature_similarity_falls_with_distance_between_bins():
    feats = coordinate_features(TOK, 16)[: TOK.n_x]
    centre = TOK.n_x // 2
    sim = F.cosine_similarity(feats[centre][None], feats, dim=1)
    near = [float(sim[centre + k]) for k in range(0, 5)]  # 0 ... 1 m away
    assert near == sorted(near, reverse=True) and near[0] == pytest.approx(1.0)
    assert float(sim[centre + 1]) > float(sim[centre + 40:].abs().max())  # 0.25 m vs >= 10 m away


def test_zero_frequencies_is_the_plain_table_and_layer():
    emb, head = CoordinateEmbedding(TOK, 16, 0), CoordinateHead(TOK, 16, 0, peak=False)
    assert emb.coord is None and head.coord is None and head.peak is None
    assert set(emb.state_dict()) == {"weight"} and set(head.state_dict()) == {"weight"}
    ids = torch.tensor([[0, TOK.n_x, TOK.mask_id]])
    torch.testing.assert_close(emb(ids), emb.weight[ids])
    h = torch.randn(3, 16)
    torch.testing.assert_close(head(h), h @ head.weight.T)


def test_features_are_not_saved_with_the_weights():
    emb = CoordinateEmbedding(TOK, 16, 4)
    assert set(emb.state_dict()) == {"weight", "coord.weight"}  # features are rebuilt from the tokenizer


def _neighbour_gain(frequencies: int) -> tuple[float, float]:
    """Fit the head to put one x bin first from a fixed hidden state; -> (gain in log p of the bin 0.25 m away,
    gain in log p of a bin 10 m away)."""
    torch.manual_seed(0)
    head = CoordinateHead(TOK, 32, frequencies, peak=False)
    h = torch.randn(1, 32)
    target = TOK.n_x // 2

    def log_p() -> torch.Tensor:
        return torch.log_softmax(head(h)[:, : TOK.n_x], dim=-1)[0]

    before = log_p().detach()
    opt = torch.optim.SGD(head.parameters(), lr=0.05)
    for _ in range(20):
        opt.zero_grad()
        F.nll_loss(log_p()[None], torch.tensor([target])).backward()
        opt.step()
    gain = log_p().detach() - before
    return float(gain[target + 1]), float(gain[target + 40])


def test_learning_one_bin_raises_its_neighbours_only_with_coordinate_features():
    # The fit concentrates mass on the target; with coordinate features the adjacent bin rises with it while a
    # distant one falls (measured: +0.7 vs -18.4), without them both fall about alike (-3.6 vs -3.5: only the
    # random initial probabilities differ).
    near, far = _neighbour_gain(16)
    assert near > far + 10.0
    near_plain, far_plain = _neighbour_gain(0)
    assert near_plain == pytest.approx(far_plain, abs=0.5)


def test_peak_is_a_discretized_gaussian_at_the_regressed_centre():
    head = CoordinateHead(TOK, 8, 0, peak=True)
    head.reset_peak()
    with torch.no_grad():
        head.weight.zero_()
        head.peak.weight.zero_()
        head.peak.bias.copy_(torch.tensor([1.234, 3.0]))  # centre 12.34 m, sharpness e^3 per (10 m)^2
    log_p = torch.log_softmax(head(torch.randn(2, 8))[:, : TOK.n_x], dim=-1)
    centres = TOK.x_centres()
    expected = torch.log_softmax(-math.exp(3.0) * (centres / 10 - 1.234) ** 2, dim=0).float()
    torch.testing.assert_close(log_p, expected.expand(2, -1), rtol=1e-4, atol=1e-4)
    assert float(centres[int(log_p[0].argmax())]) == pytest.approx(12.375)  # the bin holding 12.34 m


def test_peak_starts_flat_and_moves_to_the_data():
    head = CoordinateHead(TOK, 32, 0, peak=True)
    head.reset_peak()
    with torch.no_grad():
        head.weight.zero_()  # the peak alone
    torch.manual_seed(0)
    h = torch.randn(64, 32)
    target_m = 3.0 + 2.0 * h[:, 0]  # a coordinate linear in the hidden state
    target = torch.floor((target_m - TOK.x_min) / TOK.resolution).long().clamp(0, TOK.n_x - 1)
    logits = head(h)[:, : TOK.n_x].detach()
    assert float(logits.max() - logits.min()) < 2.5  # nearly flat at initialisation
    opt = torch.optim.Adam(head.parameters(), lr=0.05)
    for _ in range(300):
        opt.zero_grad()
        F.cross_entropy(head(h)[:, : TOK.n_x], target).backward()
        opt.step()
    predicted = TOK.x_centres()[head(h)[:, : TOK.n_x].detach().argmax(-1)].float()
    assert float((predicted - target_m).abs().mean()) < 0.5  # the regressed centre follows the data


def test_cached_coordinate_tables_follow_weight_updates_and_casts():
    emb, head = CoordinateEmbedding(TOK, 16, 4), CoordinateHead(TOK, 16, 4, peak=True)
    ids, h = torch.tensor([[0, 5, TOK.n_x + 3, TOK.mask_id]]), torch.randn(3, 16)

    def fresh() -> tuple[torch.Tensor, torch.Tensor]:  # with gradients on, nothing is cached
        with torch.enable_grad():
            return emb(ids).detach(), head(h).detach()

    with torch.no_grad():
        for _ in range(2):  # the second call reads the cache
            torch.testing.assert_close((emb(ids), head(h)), fresh())
        emb.coord.weight.add_(0.5)
        head.coord.weight.mul_(-2.0)
        torch.testing.assert_close((emb(ids), head(h)), fresh())
        emb.double(), head.double()
        h = h.double()
        assert emb(ids).dtype == head(h).dtype == torch.float64
        torch.testing.assert_close((emb(ids), head(h)), fresh())
