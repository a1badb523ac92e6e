import dataclasses
import math

import numpy as np
import pytest
import shapely
import torch

from pipeline.config import ConfigError, LossConfig
from pipeline.errors import DataError
from pipeline.losses import (
    LOSS_TERMS,
    TOTAL,
    SupervisedObjective,
    active_terms,
    arc_lengths,
    dlm_weights,
    field_log_barrier,
    field_loss,
    mask_tokens,
    perturb,
    rescale_progress,
    rotate,
    route_aux_loss,
    sap_block,
    scatter_tokens,
    self_correction_block,
    token_cross_entropy,
)
from pipeline.model.inputs import inputs_from_samples
from pipeline.model.planner import Planner
from pipeline.scene import Agents, MapData, MapPolygon, Sample
from pipeline.targets import DrivableRasterizer, TargetBuilder, dac_cost_field, eroded_drivable
from pipeline.tokens import TrajectoryTokenizer, headings_from_waypoints
from tests.factories import ROAD_TOKENS, SMALL_MODEL

TOKENS = ROAD_TOKENS  # 80 x 40 cells


def arc(radius: float, speed: float, left: bool = True) -> torch.Tensor:
    """8 waypoints at 0.5 s on a circle through the origin, tangent to x."""
    theta = speed * 0.5 * torch.arange(1, 9, dtype=torch.float64) / radius
    y = radius * (1 - theta.cos())
    return torch.stack([radius * theta.sin(), y if left else -y], dim=-1)


# --- SAP perturbations ---------------------------------------------------------------------------------------


def test_rescale_straight_constant_speed_scales_every_waypoint():
    xy = torch.stack([10.0 * 0.5 * torch.arange(1, 9, dtype=torch.float64), torch.zeros(8, dtype=torch.float64)], -1)
    for beta in (0.7, 1.0, 1.3):  # 1.3 runs past the end: extended straight along the final heading
        out = rescale_progress(xy[None], torch.tensor([beta], dtype=torch.float64))[0]
        torch.testing.assert_close(out, xy * beta)


def test_rescale_moves_waypoints_along_the_curve_by_beta():
    radius, speed = 20.0, 8.0
    xy = arc(radius, speed)[None]
    theta = speed * 0.5 * torch.arange(1, 9, dtype=torch.float64) / radius
    for beta in (0.6, 0.85, 1.0):
        out = rescale_progress(xy, torch.tensor([beta], dtype=torch.float64))[0]
        # Still on the expert's circle (not on the chords between its waypoints) ...
        centre = torch.tensor([0.0, radius], dtype=torch.float64)
        assert float((torch.linalg.vector_norm(out - centre, dim=-1) - radius).abs().max()) < 5e-3
        # ... at beta times the expert's progress along it.
        angle = torch.atan2(out[:, 0], radius - out[:, 1])
        torch.testing.assert_close(angle, beta * theta, rtol=3e-3, atol=1e-4)


def test_rescale_beyond_the_end_extends_along_the_final_heading():
    xy = arc(radius=15.0, speed=6.0)[None]
    beta = 1.25
    out = rescale_progress(xy, torch.tensor([beta], dtype=torch.float64))[0]
    d = arc_lengths(xy)[0]
    end_angle = 6.0 * 0.5 * 8 / 15.0  # the circle's tangent at the last waypoint
    overshoot = beta * float(d[-1]) - float(d[-1])
    expected_end = xy[0, -1] + overshoot * torch.tensor([math.cos(end_angle), math.sin(end_angle)],
                                                        dtype=torch.float64)
    torch.testing.assert_close(out[-1], expected_end)


def test_rescale_keeps_stops_and_stopped_tails():
    still = torch.zeros(1, 8, 2, dtype=torch.float64)
    torch.testing.assert_close(rescale_progress(still, torch.tensor([1.3], dtype=torch.float64)), still)
    stop = torch.tensor([[[2.0, 0.0], [4.0, 0.0], [5.0, 0.0]] + [[5.0, 0.0]] * 5], dtype=torch.float64)
    out = rescale_progress(stop, torch.tensor([0.5], dtype=torch.float64))[0]
    torch.testing.assert_close(out[:, 0], torch.tensor([1.0, 2.0, 2.5] + [2.5] * 5, dtype=torch.float64))


def step_headings(xy: torch.Tensor) -> torch.Tensor:
    """(1, K, 2) -> (K,) direction of each step origin -> z_1 -> ... -> z_K."""
    d = torch.diff(torch.cat([torch.zeros_like(xy[:, :1]), xy], dim=1), dim=1)[0]
    return torch.atan2(d[:, 1], d[:, 0])


def test_perturbations_keep_smoothness():
    xy = arc(radius=25.0, speed=9.0)[None]
    dh = step_headings(xy).diff()  # constant turn per step on the expert's circle
    for beta in (0.7, 1.3):
        out = rescale_progress(xy, torch.tensor([beta], dtype=torch.float64))
        dh_out = step_headings(out).diff()
        # The turn per step scales with progress and stays even (no kinks); past the end (beta > 1) the path
        # goes straight, so the turn can only drop there.
        assert float(dh_out.max()) <= beta * float(dh.max()) * 1.01
        on_curve = beta * torch.arange(1, 9) <= 8  # waypoint i still reached along the expert's path
        steady = dh_out[on_curve[1:]]
        torch.testing.assert_close(steady, torch.full_like(steady, beta * float(dh[0])), rtol=1e-2, atol=0)
        assert (dh_out >= -1e-9).all()
    rotated = rotate(xy, torch.tensor([0.1], dtype=torch.float64))
    # A rotation keeps every step length and every turn: the shape is the expert's, only its heading moves.
    torch.testing.assert_close(torch.linalg.vector_norm(rotated.diff(dim=1), dim=-1),
                               torch.linalg.vector_norm(xy.diff(dim=1), dim=-1))
    torch.testing.assert_close(step_headings(rotated).diff(), dh)


def test_rotation_turns_the_endpoint_by_alpha():
    xy = arc(radius=30.0, speed=10.0, left=False)[None]
    alpha = math.radians(6.0)
    out = rotate(xy, torch.tensor([alpha], dtype=torch.float64))[0]
    angle = lambda p: math.atan2(float(p[1]), float(p[0]))  # noqa: E731
    assert angle(out[-1]) - angle(xy[0, -1]) == pytest.approx(alpha)
    assert float(out[-1].norm()) == pytest.approx(float(xy[0, -1].norm()))


def test_perturb_draws_within_the_configured_ranges():
    xy = arc(radius=40.0, speed=10.0)[None].repeat(64, 1, 1)
    cfg = LossConfig(beta_min=0.8, beta_max=1.1, alpha_max_deg=5.0)
    out, beta, alpha = perturb(xy, cfg, torch.Generator().manual_seed(0))
    assert float(beta.min()) >= 0.8 and float(beta.max()) <= 1.1
    assert float(alpha.abs().max()) <= math.radians(5.0)
    torch.testing.assert_close(out, rotate(rescale_progress(xy, beta), alpha))
    identity, _, _ = perturb(xy, LossConfig(beta_min=1.0, beta_max=1.0, alpha_max_deg=0.0))
    torch.testing.assert_close(identity, xy)


# --- DLM -------------------------------------------------------------------------------------------------


def test_mask_tokens():
    tokens = torch.arange(16).repeat(4000, 1)
    corrupted, masked, t = mask_tokens(tokens, mask_id=99, generator=torch.Generator().manual_seed(0))
    assert torch.equal(corrupted[masked], torch.full_like(corrupted[masked], 99))
    assert torch.equal(corrupted[~masked], tokens[~masked])
    # Per row, the masked share follows that row's t; over rows E[t] = 1/2.
    assert float(masked.float().mean()) == pytest.approx(0.5, abs=0.02)
    high, low = t > 0.9, t < 0.1
    assert float(masked[high].float().mean()) > 0.85 and float(masked[low].float().mean()) < 0.15


def test_cross_entropy_hand_case_on_all_positions():
    tok = TrajectoryTokenizer(TOKENS)
    logits = torch.full((1, 16, tok.vocab_size), float("-inf"))
    targets = torch.tensor([[0, tok.n_x] * 8])
    # Every position: its target at logit 0 and one rival at logit ln 3, so -log p(target) = ln 4.
    logits[0, 0::2, 0] = 0.0
    logits[0, 0::2, 1] = math.log(3.0)
    logits[0, 1::2, tok.n_x] = 0.0
    logits[0, 1::2, tok.n_x + 1] = math.log(3.0)
    assert float(token_cross_entropy(logits, targets)) == pytest.approx(math.log(4.0))
    logits[0, 5, tok.n_x + 1] = float("-inf")  # one position certain: loss (15 ln 4 + 0) / 16
    assert float(token_cross_entropy(logits, targets)) == pytest.approx(15 * math.log(4.0) / 16)


# --- field -----------------------------------------------------------------------------------------------


def road(y_half: float = 2.0, x0: float = -50.0, x1: float = 100.0) -> MapData:
    ring = np.array([[x0, -y_half], [x1, -y_half], [x1, y_half], [x0, y_half]], np.float32)
    return MapData([MapPolygon("r", "ROADBLOCK", ring)], [], np.zeros((0, 2), np.float32), [])


def test_rasterizer_matches_dense_contains_xy():
    tok = TrajectoryTokenizer(TOKENS)
    raster = DrivableRasterizer(tok)
    l_shape = np.array([[0, -3], [20, -3], [20, 9.3], [16.1, 9.3], [16.1, 1.2], [0, 1.2]], np.float32)
    beyond = np.array([[30, -20], [50, -20], [50, -7.7], [30, -7.7]], np.float32)  # crosses the grid's edge
    bowtie = np.array([[2, 4], [8, 8], [8, 4], [2, 8]], np.float32)  # invalid ring: made valid
    lane = np.array([[-4, -10], [36, -10], [36, 10], [-4, 10]], np.float32)  # not drivable
    m = MapData([MapPolygon("a", "ROADBLOCK", l_shape), MapPolygon("b", "CARPARK_AREA", beyond),
                 MapPolygon("c", "INTERSECTION", bowtie), MapPolygon("d", "LANE", lane)],
                [], np.zeros((0, 2), np.float32), [])
    gx, gy = np.meshgrid(tok.x_centres().numpy(), tok.y_centres().numpy(), indexing="ij")
    area = shapely.union_all(shapely.make_valid(np.array([shapely.Polygon(r) for r in (l_shape, beyond, bowtie)])))
    expected = shapely.contains_xy(area, gx, gy)
    got = raster(m)
    assert got.shape == (tok.n_x, tok.n_y)
    assert np.array_equal(got, expected)
    assert expected.sum() > 100 and (~expected).sum() > 100
    assert not raster(MapData([], [], np.zeros((0, 2)), [])).any()
    broken = MapData([MapPolygon("z", "ROADBLOCK", np.array([[0, 0], [1, np.nan], [1, 1]]))], [], np.zeros((0, 2)), [])
    with pytest.raises(DataError, match=r"map.polygons\[z\].exterior"):
        raster(broken, "file.tar:key")


def test_dac_cost_field_hand_case():
    tok = TrajectoryTokenizer(TOKENS)
    drivable = DrivableRasterizer(tok)(road(y_half=2.0))
    cost = dac_cost_field(drivable, tok.resolution, r_dac=2.0, eps_safe=0.5)
    ys = tok.y_centres().numpy()
    # Drivable centres: |y| < 2, so the nearest lies at y = +-1.75; a centre at y outside is |y| - 1.75 away.
    for j, y in enumerate(ys):
        d = max(0.0, abs(y) - 1.75)
        assert cost[10, j] == pytest.approx(max(0.0, 2.0 * d - 0.5)), y
    assert (cost[:, np.abs(ys) < 2] == 0).all()
    assert cost[0, np.argmin(np.abs(ys - 2.25))] == pytest.approx(0.5)  # 0.5 m out: 2 * 0.5 - 0.5
    with pytest.raises(ValueError, match="no drivable cell"):
        dac_cost_field(np.zeros((3, 3), bool), 0.5, 1.0, 0.5)


def test_eroded_drivable_hand_case():
    tok = TrajectoryTokenizer(TOKENS)
    drivable = DrivableRasterizer(tok)(road(y_half=2.0))
    assert eroded_drivable(drivable, tok.resolution, 0.0) is drivable
    ys = tok.y_centres().numpy()
    # Edge at |y| = 2 (half a cell beyond the centres at +-1.75): 1.15 m inside means |y| <= 0.85, on the grid's
    # centres (0.5 m apart, at +-0.25, +-0.75, ...) |y| <= 0.75.
    eroded = eroded_drivable(drivable, tok.resolution, 1.15)
    assert np.array_equal(eroded[10], np.abs(ys) <= 0.75 + 1e-6)
    assert not eroded_drivable(drivable, tok.resolution, 2.5).any()
    cost = dac_cost_field(eroded, tok.resolution, r_dac=1.0, eps_safe=0.0)
    # The outermost drivable centre (y = 1.75) is 1 m from the nearest kept one (0.75): there the ego's side
    # would overhang the edge; without the margin its cost is 0.
    assert cost[10, np.argmin(np.abs(ys - 1.75))] == pytest.approx(1.0)
    assert dac_cost_field(drivable, tok.resolution, 1.0, 0.0)[10, np.argmin(np.abs(ys - 1.75))] == 0
    assert cost[10, np.argmin(np.abs(ys))] == 0


def test_field_margin_reaches_the_targets():
    tok = TrajectoryTokenizer(TOKENS)
    s = sample(0)  # a road 6 m wide
    plain = TargetBuilder(tok, LossConfig(eps_safe=0.0))([s])
    margin = TargetBuilder(tok, LossConfig(eps_safe=0.0, field_margin=1.15))([s])
    assert bool(plain.field_valid[0]) and bool(margin.field_valid[0])
    assert (margin.cost >= plain.cost).all() and (margin.cost > plain.cost).any()
    narrow = TargetBuilder(tok, LossConfig(field_margin=3.5))([s])
    assert not bool(narrow.field_valid[0])
    with pytest.raises(ValueError, match="loss.field_margin"):
        TargetBuilder(tok, LossConfig(field_margin=-1.0))


def _peaked_logits(tok: TrajectoryTokenizer, x_bins: list[int], y_bin: int) -> torch.Tensor:
    """p_x uniform over x_bins, p_y one-hot at y_bin, at every waypoint (the other logits -inf)."""
    logits = torch.full((1, 16, tok.vocab_size), float("-inf"), dtype=torch.float64)
    logits[0, 0::2, x_bins] = 0.0
    logits[0, 1::2, tok.n_x + y_bin] = 0.0
    return logits


def test_field_loss_hand_case_and_growth_with_distance():
    tok = TrajectoryTokenizer(TOKENS)
    cost = torch.from_numpy(dac_cost_field(DrivableRasterizer(tok)(road()), tok.resolution, 1.0, 0.5))[None]
    valid = torch.tensor([True])
    ys = tok.y_centres().numpy()
    inside, out_1, out_2, out_4 = (int(np.argmin(np.abs(ys - v))) for v in (0.25, 4.25, 5.25, 7.25))
    # All mass inside the drivable area: no loss.
    assert float(field_loss(_peaked_logits(tok, [10, 11], inside), cost.double(), valid, tok)) == 0.0
    # p = 1/2 on two cells at the same lateral offset: 8 waypoints x 2 cells x -ln(1/2) x C.
    c = float(cost[0, 10, out_2])
    assert c == pytest.approx(5.25 - 1.75 - 0.5)
    got = float(field_loss(_peaked_logits(tok, [10, 11], out_2), cost.double(), valid, tok))
    assert got == pytest.approx(8 * 2 * math.log(2.0) * c)
    losses = [float(field_loss(_peaked_logits(tok, [10, 11], j), cost.double(), valid, tok))
              for j in (out_1, out_2, out_4)]
    assert 0 < losses[0] < losses[1] < losses[2]


def test_field_log_barrier_matches_dense_reference():
    g = torch.Generator().manual_seed(0)
    b, t, nx, ny = 3, 8, 80, 40
    cost = 5 * torch.rand(b, nx, ny, generator=g, dtype=torch.float64)
    for scale in (1.0, 6.0, 25.0):  # spread out -> sharply peaked marginals
        lx = (scale * torch.randn(b, t, nx, generator=g, dtype=torch.float64)).requires_grad_()
        ly = (scale * torch.randn(b, t, ny, generator=g, dtype=torch.float64)).requires_grad_()
        p = lx.softmax(-1)[..., :, None] * ly.softmax(-1)[..., None, :]
        dense = (-torch.log1p(-p.clamp(max=1 - 1e-6)) * cost[:, None]).sum((1, 2, 3))
        fast = field_log_barrier(lx.log_softmax(-1), ly.log_softmax(-1), cost)
        torch.testing.assert_close(fast, dense, rtol=1e-5, atol=0)
        g_dense = torch.autograd.grad(dense.sum(), (lx, ly))
        g_fast = torch.autograd.grad(fast.sum(), (lx, ly))
        for a, e in zip(g_fast, g_dense):
            torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-4 * float(e.abs().max()))


def test_field_loss_skips_rows_without_a_field():
    tok = TrajectoryTokenizer(TOKENS)
    cost = torch.from_numpy(dac_cost_field(DrivableRasterizer(tok)(road()), tok.resolution, 1.0, 0.5))
    ys = tok.y_centres().numpy()
    out = int(np.argmin(np.abs(ys - 6.25)))
    logits = torch.cat([_peaked_logits(tok, [5], out), _peaked_logits(tok, [5], out)])
    costs = torch.stack([cost, cost]).double()
    one = float(field_loss(logits[:1], costs[:1], torch.tensor([True]), tok))
    assert float(field_loss(logits, costs, torch.tensor([True, False]), tok)) == pytest.approx(one)
    assert float(field_loss(logits, costs, torch.tensor([False, False]), tok)) == 0.0


# --- the objective ----------------------------------------------------------------------------------------

MODEL = SMALL_MODEL
AUX_MODEL = dataclasses.replace(MODEL, route_aux_points=4)


def sample(i: int, with_road: bool = True) -> Sample:
    rng = np.random.default_rng(i)
    xy = arc(radius=30.0 + 10 * i, speed=5.0 + i, left=i % 2 == 0).numpy()
    expert = np.concatenate([xy, headings_from_waypoints(torch.from_numpy(xy)).numpy()[:, None]], 1)
    return Sample(
        ego_history=np.c_[np.zeros((4, 3)), np.full((4, 1), 5.0 + i), np.zeros((4, 3))].astype(np.float32),
        command=1, instruction="keep lane", expert=expert.astype(np.float32), agents=Agents.empty(),
        map=road(y_half=3.0) if with_road else MapData([], [], np.zeros((0, 2), np.float32), []),
        cameras=rng.integers(0, 256, (2, 3, 16, 32, 3), dtype=np.uint8),
        meta={"source": "test", "log": "l", "ego_id": str(i), "t0": 0.0, "split": "train"},
    )


def make_batch(cfg: LossConfig, n: int = 3):
    tok = TrajectoryTokenizer(TOKENS)
    torch.manual_seed(0)
    spec = MODEL.spec()
    planner = Planner(spec, tok)
    samples = [sample(i, with_road=i != 1) for i in range(n)]
    return planner, tok, inputs_from_samples(samples, spec), TargetBuilder(tok, cfg)(samples)


def test_targets_from_samples():
    planner, tok, _, targets = make_batch(LossConfig())
    assert targets.tokens.shape == (3, 16) and targets.cost.shape == (3, tok.n_x, tok.n_y)
    assert targets.field_valid.tolist() == [True, False, True]
    assert torch.equal(targets.tokens, tok.tokenize(targets.expert_xy).tokens)
    bad = sample(0)
    bad.expert = bad.expert[:5]
    with pytest.raises(DataError, match="expert"):
        TargetBuilder(tok, LossConfig())([bad])
    assert TargetBuilder(tok, LossConfig(use_field=False))([sample(0)]).cost is None


def test_supervised_loss_combines_the_switched_terms():
    cfg = LossConfig(lambda_sap=0.3, lambda_field=0.02, lambda_self=0.4)
    planner, tok, inputs, targets = make_batch(cfg)
    full = SupervisedObjective(tok, cfg, planner.spec)(planner, inputs, targets, torch.Generator().manual_seed(5))
    expected = full["dlm"] + 0.3 * full["sap"] + 0.02 * full["field"] + 0.4 * full["self"]
    torch.testing.assert_close(full[TOTAL], expected)
    assert float(full["field"].detach()) > 0 and 0 <= float(full["dlm_acc"]) <= 1
    assert 0 < float(full["self_wrong"]) < 1  # an untrained model's one-step draft is partly wrong

    # The same draws (mask first, then perturbation) with SAP off: the DLM, field and self terms are unchanged.
    no_sap = LossConfig(use_sap=False, lambda_field=0.02, lambda_self=0.4)
    part = SupervisedObjective(tok, no_sap, planner.spec)(planner, inputs, targets, torch.Generator().manual_seed(5))
    assert "sap" not in part
    torch.testing.assert_close(part["dlm"], full["dlm"])
    torch.testing.assert_close(part["self"], full["self"])
    torch.testing.assert_close(part[TOTAL], full["dlm"] + 0.02 * full["field"] + 0.4 * full["self"])

    only_sap = LossConfig(use_dlm=False, use_field=False)
    _, _, _, plain = make_batch(only_sap)
    sap = SupervisedObjective(tok, only_sap, planner.spec)(planner, inputs, plain, torch.Generator().manual_seed(5))
    assert set(sap) == {TOTAL, "sap", "sap_acc", "sap_clamped"}
    torch.testing.assert_close(sap[TOTAL], 0.5 * sap["sap"])
    with pytest.raises(ValueError, match="at least one term"):
        LossConfig(use_dlm=False, use_sap=False, use_field=False)
    with pytest.raises(ValueError, match="no cost field"):
        SupervisedObjective(tok, cfg, planner.spec)(planner, inputs, plain)


def test_the_terms_are_declared_once_and_summed_where_they_are_on():
    assert [t.name for t in LOSS_TERMS] == ["dlm", "field", "sap", "self", "route_aux"]
    cfg = LossConfig(use_sap=False, lambda_field=0.3, lambda_route_aux=0.7, lambda_self=0.2)
    assert [t.name for t in active_terms(cfg, MODEL.spec())] == ["dlm", "field", "self"]
    assert [t.name for t in active_terms(cfg, AUX_MODEL.spec())] == ["dlm", "field", "self", "route_aux"]
    assert [t.weight(cfg) for t in LOSS_TERMS] == [1.0, 0.3, 0.5, 0.2, 0.7]
    # the self-correction pairs are built from the DLM block: off with it, and off at weight 0
    assert "self" not in [t.name for t in active_terms(dataclasses.replace(cfg, use_dlm=False), MODEL.spec())]
    assert "self" not in [t.name for t in active_terms(dataclasses.replace(cfg, lambda_self=0.0), MODEL.spec())]


def test_dlm_positions_weight_the_cross_entropy_by_hand():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 16, 9, generator=g)
    targets = torch.randint(0, 9, (2, 16), generator=g)
    masked = torch.rand(2, 16, generator=g) < 0.5
    per_token = -torch.log_softmax(logits, -1).gather(-1, targets[..., None])[..., 0]

    def loss(positions: str, visible_weight: float = 0.1) -> torch.Tensor:
        cfg = LossConfig(dlm_positions=positions, visible_weight=visible_weight)
        return token_cross_entropy(logits, targets, dlm_weights(masked, cfg))

    torch.testing.assert_close(loss("all"), per_token.mean())  # eq. 1 as written
    torch.testing.assert_close(loss("masked"), per_token[masked].mean())
    expected = (per_token[masked].sum() + 0.25 * per_token[~masked].sum()) / (masked.sum() + 0.25 * (~masked).sum())
    torch.testing.assert_close(loss("weighted", 0.25), expected)
    torch.testing.assert_close(loss("weighted", 1.0), loss("all"))
    torch.testing.assert_close(loss("weighted", 0.0), loss("masked"))
    with pytest.raises(ConfigError, match="loss.dlm_positions"):
        LossConfig(dlm_positions="visible")
    with pytest.raises(ConfigError, match="loss.visible_weight"):
        LossConfig(visible_weight=1.5)


def test_sap_block_with_the_clean_goal_keeps_and_leaves_the_goal_unsupervised():
    tok = TrajectoryTokenizer(TOKENS)
    _, _, _, targets = make_batch(LossConfig(use_field=False), n=3)
    paper = LossConfig(sap_goal="perturbed", sap_scatter=0.0, beta_min=1.2, beta_max=1.3)
    moved, weights, _ = sap_block(targets, paper, tok, torch.Generator().manual_seed(1))
    assert weights is None and not torch.equal(moved[:, 14:], targets.tokens[:, 14:])  # eqs. 6-9: the goal moves
    clean = dataclasses.replace(paper, sap_goal="clean")
    kept, weights, _ = sap_block(targets, clean, tok, torch.Generator().manual_seed(1))
    assert torch.equal(kept[:, 14:], targets.tokens[:, 14:])  # the inference condition: the goal is given
    assert torch.equal(kept[:, :14], moved[:, :14])  # the same perturbation elsewhere
    assert weights.tolist() == [[1.0] * 14 + [0.0] * 2] * 3


def test_scatter_moves_non_goal_tokens_by_whole_bins_along_their_own_axis():
    tok = TrajectoryTokenizer(TOKENS)
    n = 4000
    centre = torch.tensor([tok.n_x // 2, tok.n_x + tok.n_y // 2] * 8).expand(n, 16)
    g = torch.Generator().manual_seed(0)
    assert torch.equal(scatter_tokens(centre, 0.0, 2.0, tok, g), centre)
    out = scatter_tokens(centre, 0.5, 2.0, tok, g)
    assert torch.equal(out[:, 14:], centre[:, 14:])  # the goal is never moved
    step = (out - centre)[:, :14].double()
    # moved with probability 0.5 by round(N(0, 2)): P(step != 0) = 0.5 * P(|N(0, 2)| >= 0.5) = 0.5 * 0.8026
    assert abs(float((step != 0).double().mean()) - 0.5 * 0.8026) < 0.02
    assert abs(float(step.pow(2).mean()) - 0.5 * (4 + 1 / 12)) < 0.2  # E[round(N)^2] ~ 4 + 1/12
    edge = torch.tensor([0, tok.n_x] * 8).expand(n, 16)  # the first bins: moves below them are clamped
    out = scatter_tokens(edge, 1.0, 3.0, tok, g)
    assert (out[:, 0::2] >= 0).all() and (out[:, 0::2] < tok.n_x).all()
    assert (out[:, 1::2] >= tok.n_x).all() and (out[:, 1::2] < tok.n_x + tok.n_y).all()


def test_self_correction_block_is_the_one_step_draft_with_the_clean_goal():
    clean = torch.arange(16)[None].repeat(2, 1)
    corrupted = clean.clone()
    masked = torch.zeros(2, 16, dtype=torch.bool)
    masked[0, [1, 5, 15]] = True
    masked[1, [0, 14]] = True
    corrupted[masked] = 99
    logits = torch.zeros(2, 16, 100)
    logits[..., 42] = 1.0  # the model says 42 everywhere
    out = self_correction_block(logits.requires_grad_(), corrupted, masked, clean)
    expected = clean.clone()
    expected[0, [1, 5]] = 42  # its guesses where it was masked; the goal (14, 15) clean; the rest as shown
    expected[1, 0] = 42
    assert torch.equal(out, expected) and not out.requires_grad


def test_supervised_loss_trains_the_planner():
    cfg = LossConfig()
    planner, tok, inputs, targets = make_batch(cfg, n=2)
    first, last = fit(SupervisedObjective(tok, cfg, planner.spec), planner, inputs, targets, steps=25, term=TOTAL)
    assert last < 0.6 * first


def fit(objective, planner, inputs, targets, steps: int, term: str) -> tuple[float, float]:
    """Adam steps on one batch -> the objective's `term` at the first and the last step."""
    opt = torch.optim.Adam(planner.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    values = []
    for _ in range(steps):
        out = objective(planner, inputs, targets, g)
        opt.zero_grad()
        out[TOTAL].backward()
        opt.step()
        values.append(float(out[term].detach()))
    return values[0], values[-1]


# --- the auxiliary route head (training only) --------------------------------------------------------------


def route_sample(i: int, route: np.ndarray) -> Sample:
    s = sample(i)
    s.map = MapData(s.map.polygons, [], route.astype(np.float32), [])
    return s


def test_route_aux_targets_hand_case():
    # Points every 5 m from the ego's projection (x = 0) along y = 1 to x = 12: three of four on the route.
    tok = TrajectoryTokenizer(TOKENS)
    s = route_sample(0, np.array([[-10.0, 1.0], [12.0, 1.0]]))
    t = TargetBuilder(tok, LossConfig(), route_aux_points=4, route_spacing=5.0)([s, route_sample(1, np.zeros((1, 2)))])
    assert t.route_valid.tolist() == [[True, True, True, False], [False] * 4]
    torch.testing.assert_close(t.route_xy[0, :3], torch.tensor([[0.0, 1.0], [5.0, 1.0], [10.0, 1.0]]))
    assert TargetBuilder(tok, LossConfig())([s]).route_xy is None


def test_route_aux_loss_hand_case():
    predicted = torch.tensor([[[0.5, 0.0], [3.0, 0.0], [100.0, 100.0]]])
    target = torch.zeros(1, 3, 2)
    valid = torch.tensor([[True, True, False]])
    # Huber with a 1 m knee: 0.5 * 0.5^2 = 0.125 for the first point, 3 - 0.5 = 2.5 for the second; the third
    # is off the route and counts for nothing.
    torch.testing.assert_close(route_aux_loss(predicted, target, valid), torch.tensor((0.125 + 2.5) / 2))
    assert float(route_aux_loss(predicted, target, torch.zeros(1, 3, dtype=torch.bool))) == 0.0


def aux_batch(cfg: LossConfig):
    tok = TrajectoryTokenizer(TOKENS)
    torch.manual_seed(0)
    spec = AUX_MODEL.spec()
    planner = Planner(spec, tok)
    route = np.array([[-10.0, 0.5], [40.0, 2.0]])
    samples = [route_sample(i, route + [0.0, i]) for i in range(3)]
    targets = TargetBuilder(tok, cfg, spec.route_aux_points, spec.route_spacing)(samples)
    return planner, tok, inputs_from_samples(samples, spec), targets


def test_route_aux_term_joins_the_objective():
    cfg = LossConfig(lambda_route_aux=0.7)
    planner, tok, inputs, targets = aux_batch(cfg)
    out = SupervisedObjective(tok, cfg, planner.spec)(planner, inputs, targets, torch.Generator().manual_seed(5))
    cache, predicted = planner.encode_prompt_with_route_aux(inputs)
    torch.testing.assert_close(out["route_aux"], route_aux_loss(predicted, targets.route_xy, targets.route_valid))
    torch.testing.assert_close(out[TOTAL], out["dlm"] + 0.5 * out["sap"] + 0.1 * out["field"]
                               + cfg.lambda_self * out["self"] + 0.7 * out["route_aux"])
    # The same prompt cache as the plain encoding: plans never see the head.
    plain = planner.encode_prompt(inputs)
    for a, b in zip(cache.keys + cache.values, plain.keys + plain.values):
        torch.testing.assert_close(a, b)
    # The head's loss alone reaches the camera encoder (it is what the term is for) but not the action head.
    planner.zero_grad()
    out["route_aux"].backward()
    assert planner.camera_encoder.patch.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in planner.action_head.parameters())
    with pytest.raises(ValueError, match="no route points"):
        SupervisedObjective(tok, cfg, planner.spec)(planner, inputs, make_batch(cfg)[3])
    with pytest.raises(ValueError, match="lambda_route_aux"):
        LossConfig(lambda_route_aux=-1.0)


def test_route_aux_head_learns_the_route():
    cfg = LossConfig(use_sap=False, use_field=False)
    planner, tok, inputs, targets = aux_batch(cfg)
    first, last = fit(SupervisedObjective(tok, cfg, planner.spec), planner, inputs, targets, steps=40, term="route_aux")
    assert last < 0.2 * first
