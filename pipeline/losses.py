"""The supervised objective of paper §4 (eq. 12): L_sup = L_DLM + λ_SAP L_SAP + λ_field L_field.

- L_DLM (eq. 1): each action token masked with probability t ~ U(0, 1) (one t per sample), cross-entropy on all
  16 positions.
- L_SAP (eqs. 6-9): the expert waypoints perturbed before tokenization (arc-length rescale by β, then rotation
  by α about the ego origin); the perturbed tokens are the input, unmasked, and the clean tokens the target.
- L_field (eqs. 10-11): per waypoint, the product of the x and y marginals on the token grid against the DAC cost
  field of the sample's drivable area, with the log barrier -log(1 - p) C, summed over waypoints and cells.
  With loss.field_margin > 0 the area is first eroded by that many metres (see eroded_drivable).

With model.route_aux_points > 0 the objective adds λ_route_aux L_route_aux, a training-only auxiliary term (not the
paper's): the route centreline ahead regressed from the prompt embeddings (pipeline.model.route_aux).

The cost field is per sample and is built in the data loader (`TargetBuilder`): 12-18 ms a sample on the
default 544 x 256 grid with NGSIM maps on a 2-core CPU, about half of it the EDT. The field loss itself never
forms the (B, 8, n_x, n_y) product (see field_log_barrier): ~17 ms forward + backward for a batch of 32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import shapely
import torch
import torch.nn.functional as F
from scipy import ndimage

from pipeline.errors import DataError
from pipeline.config import LossConfig
from pipeline.model.inputs import POSITION_SCALE, PlannerInputs, route_features
from pipeline.model.planner import Planner
from pipeline.scene import DRIVABLE_POLYGON_TYPES, FUTURE_STEPS, MapData, Sample
from pipeline.tokens import TrajectoryTokenizer, headings_from_waypoints

# --- structure-aware perturbations (eqs. 6-7) -----------------------------------------------------------------


def arc_lengths(xy: torch.Tensor) -> torch.Tensor:
    """(B, K, 2) -> (B, K) arc length along the polyline origin -> z_1 -> ... -> z_K at each waypoint."""
    prev = torch.cat([torch.zeros_like(xy[:, :1]), xy[:, :-1]], dim=1)
    return torch.linalg.vector_norm(xy - prev, dim=-1).cumsum(dim=1)


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def rescale_progress(xy: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """Eq. 6: z~_i = Interp(z, β d_i), d_i the arc length from the origin to waypoint i.

    Interp runs along the smooth path through origin and waypoints (cubic Hermite per segment, tangents from
    neighbouring waypoints as in Catmull-Rom, the ego's heading at the origin), so the moved waypoints keep the
    expert's curvature instead of cutting its corners. Past the end (β > 1) the path goes on straight along
    its final tangent."""
    b, k, _ = xy.shape
    pts = torch.cat([torch.zeros_like(xy[:, :1]), xy], dim=1)  # (B, K+1, 2) vertices, origin first
    d = torch.cat([torch.zeros_like(xy[:, :1, 0]), arc_lengths(xy)], dim=1)  # (B, K+1)
    # Tangents: along the ego's heading at the origin (0 in its own frame; backwards when reversing), central
    # differences inside, and at the end the previous tangent mirrored about the last chord (exact on a circle).
    # A stopped end keeps the heading of the last motion.
    start = torch.stack([torch.where(xy[:, 0, 0] < 0, -1.0, 1.0).to(xy.dtype), torch.zeros_like(xy[:, 0, 0])], -1)
    inner = _unit(torch.cat([start[:, None], pts[:, 2:] - pts[:, :-2]], dim=1))  # vertices 0 .. K-1
    chord, prev = _unit(pts[:, -1] - pts[:, -2]), inner[:, -1]
    reflected = 2 * (chord * prev).sum(-1, keepdim=True) * chord - prev
    h = headings_from_waypoints(xy)[:, -1]
    moving = torch.linalg.vector_norm(pts[:, -1] - pts[:, -2], dim=-1) > 1e-6
    final = torch.where(moving[:, None], reflected, torch.stack([h.cos(), h.sin()], dim=-1))
    tangents = torch.cat([inner, final[:, None]], dim=1)
    s = beta[:, None] * d[:, 1:]  # (B, K) arc length to reach
    end = torch.searchsorted(d.contiguous(), s.contiguous(), right=True).clamp(1, k)  # segment end vertex
    take = lambda v, i: v.gather(1, i[..., None].expand(b, k, v.shape[-1]))  # noqa: E731
    d0, d1 = d.gather(1, end - 1), d.gather(1, end)
    seg = d1 - d0
    u = torch.where(seg > 0, (s - d0) / seg.clamp(min=1e-12), torch.zeros_like(s)).clamp(0, 1)[..., None]
    u2, u3 = u * u, u * u * u
    length = seg[..., None]
    on_path = ((2 * u3 - 3 * u2 + 1) * take(pts, end - 1) + (u3 - 2 * u2 + u) * length * take(tangents, end - 1)
               + (3 * u2 - 2 * u3) * take(pts, end) + (u3 - u2) * length * take(tangents, end))
    total = d[:, -1:]
    beyond = xy[:, -1:] + (s - total).clamp(min=0)[..., None] * final[:, None]
    return torch.where((s > total)[..., None], beyond, on_path)


def rotate(xy: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Eq. 7: z~_i = R(α) z_i about the ego origin."""
    c, s = alpha.cos()[:, None], alpha.sin()[:, None]
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1)


def perturb(xy: torch.Tensor, cfg: LossConfig, generator: torch.Generator | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Both families at once, β ~ U(beta_min, beta_max), α ~ U(-alpha_max, alpha_max) per sample (they commute:
    a rotation about the origin keeps arc lengths). A range of zero width switches a family off.
    -> (perturbed (B, K, 2), β (B,), α (B,) radians)."""
    n = xy.shape[0]
    u = torch.rand(2, n, generator=generator, device=xy.device, dtype=xy.dtype)
    beta = cfg.beta_min + (cfg.beta_max - cfg.beta_min) * u[0]
    alpha = math.radians(cfg.alpha_max_deg) * (2 * u[1] - 1)
    return rotate(rescale_progress(xy, beta), alpha), beta, alpha


# --- masked diffusion (eq. 1) -------------------------------------------------------------------------------


def mask_tokens(tokens: torch.Tensor, mask_id: int, generator: torch.Generator | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forward process: t ~ U(0, 1) per row, each token replaced by [MASK] with probability t.
    -> (corrupted tokens, mask (B, L) bool, t (B,))."""
    t = torch.rand(tokens.shape[0], generator=generator, device=tokens.device)
    masked = torch.rand(tokens.shape, generator=generator, device=tokens.device) < t[:, None]
    return torch.where(masked, torch.full_like(tokens, mask_id), tokens), masked, t


def token_cross_entropy(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over rows and all L positions of -log p(target): eq. 1 (masked input) and eq. 9 (perturbed input)."""
    return F.cross_entropy(logits.flatten(0, 1).float(), targets.flatten())


def token_accuracy(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    return (logits.argmax(-1) == targets).float().mean()


# --- drivable-area field (eqs. 10-11) -----------------------------------------------------------------------


class DrivableRasterizer:
    """The drivable area (union of ROADBLOCK / INTERSECTION / CARPARK_AREA polygons) on the token grid.

    contains_xy at every cell centre, coarse to fine: a block of `block` x `block` cells wholly inside the area
    (or wholly apart from it) is settled by one box test; only centres in boundary blocks are tested one by one.
    The block boxes are fixed in the ego frame and built once."""

    def __init__(self, tokenizer: TrajectoryTokenizer, block: int = 8):
        self.xs, self.ys = tokenizer.x_centres().numpy(), tokenizer.y_centres().numpy()
        self.block, half = block, tokenizer.resolution / 2
        nx, ny = len(self.xs), len(self.ys)
        x_lo, y_lo = self.xs[::block] - half, self.ys[::block] - half
        x_hi = self.xs[np.minimum(np.arange(len(x_lo)) * block + block, nx) - 1] + half
        y_hi = self.ys[np.minimum(np.arange(len(y_lo)) * block + block, ny) - 1] + half
        bx0, by0 = np.meshgrid(x_lo, y_lo, indexing="ij")
        bx1, by1 = np.meshgrid(x_hi, y_hi, indexing="ij")
        self.boxes = shapely.box(bx0, by0, bx1, by1)
        # Clip one cell beyond the outer centres: a centre on the clip edge would not count as inside.
        r = tokenizer.resolution
        self.clip = (self.xs[0] - r, self.ys[0] - r, self.xs[-1] + r, self.ys[-1] + r)

    def _expand(self, blocks: np.ndarray) -> np.ndarray:
        b = self.block
        return np.repeat(np.repeat(blocks, b, 0), b, 1)[: len(self.xs), : len(self.ys)]

    def __call__(self, map_data: MapData, source: str = "sample") -> np.ndarray:
        """-> (n_x, n_y) bool, True at cell centres inside the drivable area. Malformed polygons raise DataError
        naming `source` and the polygon."""
        rings = []
        for p in map_data.polygons_of(DRIVABLE_POLYGON_TYPES):
            ring = np.asarray(p.exterior, dtype=np.float64)
            if ring.ndim != 2 or ring.shape[1] != 2 or len(ring) < 3 or not np.isfinite(ring).all():
                raise DataError(source, f"map.polygons[{p.id}].exterior",
                                f"(P >= 3, 2) finite points, got shape {ring.shape}")
            rings.append(ring)
        inside = np.zeros((len(self.xs), len(self.ys)), dtype=bool)
        if not rings:
            return inside
        polygons = shapely.polygons(shapely.linearrings(
            np.concatenate(rings), indices=np.repeat(np.arange(len(rings)), [len(r) for r in rings])))
        area = shapely.union_all(shapely.clip_by_rect(shapely.make_valid(polygons), *self.clip))
        shapely.prepare(area)
        whole = shapely.contains(area, self.boxes)
        mixed = shapely.intersects(area, self.boxes) & ~whole
        inside = self._expand(whole)
        ix, iy = np.nonzero(self._expand(mixed))
        inside[ix, iy] = shapely.contains_xy(area, self.xs[ix], self.ys[iy])
        return inside


def dac_cost_field(drivable: np.ndarray, resolution: float, r_dac: float, eps_safe: float) -> np.ndarray:
    """Eq. 11: C = max(0, r_DAC * d_out - eps_safe), d_out the distance (m) from each cell centre to the nearest
    drivable cell centre, 0 inside. Only the drivable area on the grid counts. Needs a drivable cell."""
    if not drivable.any():
        raise ValueError("dac_cost_field: no drivable cell on the token grid")
    d_out = ndimage.distance_transform_edt(~drivable, sampling=resolution)
    return np.maximum(0.0, r_dac * d_out - eps_safe).astype(np.float32)


def eroded_drivable(drivable: np.ndarray, resolution: float, margin: float) -> np.ndarray:
    """The cells whose centre lies at least `margin` metres inside the drivable area, the edge taken half a cell
    beyond the last drivable centre; margin 0 returns the area unchanged. Cells on the grid's border count as
    interior (the area beyond the grid is unknown)."""
    if margin == 0:
        return drivable
    d_in = ndimage.distance_transform_edt(drivable, sampling=resolution) - resolution / 2
    return d_in >= margin


def field_log_barrier(log_px: torch.Tensor, log_py: torch.Tensor, cost: torch.Tensor,
                      series_terms: int = 4, exact_above: float = 0.1) -> torch.Tensor:
    """Eq. 10 per row: sum over waypoints t and cells (i, j) of -log(1 - p_x^t[i] p_y^t[j]) C[i, j].

    log_px (B, T, n_x), log_py (B, T, n_y), cost (B, n_x, n_y) -> (B,). Computed without the (B, T, n_x, n_y)
    tensor: -log(1 - p) = sum_n p^n / n, and sum_ij C_ij (p_x[i] p_y[j])^n = (p_x^n)^T C (p_y^n) is a matrix
    product. The series is cut after `series_terms`; the few cells with p > exact_above (at most 1/exact_above
    bins per axis) are corrected to the exact value, so the relative truncation error elsewhere is below
    exact_above^N / ((N+1)(1-exact_above)) (2e-5 at the defaults)."""
    px, py = log_px.exp(), log_py.exp()
    total = torch.zeros(px.shape[:2], dtype=px.dtype, device=px.device)
    for n in range(1, series_terms + 1):
        total = total + (torch.bmm(px.pow(n), cost) * py.pow(n)).sum(-1) / n
    k = min(int(1 / exact_above), px.shape[-1], py.shape[-1])
    top_px, ix = px.topk(k, dim=-1)  # (B, T, k)
    top_py, iy = py.topk(k, dim=-1)
    p = (top_px[..., :, None] * top_py[..., None, :]).clamp(max=1 - 1e-6)  # (B, T, k, k)
    rows = cost.gather(1, ix[..., None].expand(*ix.shape, cost.shape[-1]).flatten(1, 2))  # (B, T*k, n_y)
    c = rows.view(*ix.shape, -1).gather(-1, iy[..., None, :].expand(*ix.shape, k))  # (B, T, k, k)
    series = sum(p.pow(n) / n for n in range(1, series_terms + 1))
    correction = torch.where(p > exact_above, -torch.log1p(-p) - series, torch.zeros_like(p)) * c
    return (total + correction.sum((-1, -2))).sum(-1)


def field_loss(logits: torch.Tensor, cost: torch.Tensor, valid: torch.Tensor,
               tokenizer: TrajectoryTokenizer) -> torch.Tensor:
    """Mean over rows with a cost field (valid) of the per-row log barrier; 0 when no row has one."""
    if not bool(valid.any()):
        return logits.new_zeros(())
    log_px, log_py = tokenizer.axis_log_probs(logits[valid])
    return field_log_barrier(log_px, log_py, cost[valid].to(log_px.dtype)).mean()


# --- targets and the objective ------------------------------------------------------------------------------


@dataclass(frozen=True)
class SupervisedTargets:
    expert_xy: torch.Tensor  # (B, 8, 2) float32, metres
    tokens: torch.Tensor  # (B, 16) int64 clean tokens
    clamped: torch.Tensor  # (B, 16) bool: expert coordinate outside the token range
    cost: torch.Tensor | None  # (B, n_x, n_y) float32 DAC cost field (None when the field loss is off)
    field_valid: torch.Tensor | None  # (B,) bool: the sample has drivable area on the grid
    route_xy: torch.Tensor | None = None  # (B, K, 2) float32 route points in metres (None: no auxiliary route head)
    route_valid: torch.Tensor | None = None  # (B, K) bool: the point lies on the route

    def to(self, device: torch.device | str) -> "SupervisedTargets":
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        return SupervisedTargets(*(move(getattr(self, f)) for f in self.__dataclass_fields__))


class TargetBuilder:
    """Samples -> SupervisedTargets, in the data loader: the expert's tokens; when the field loss is on, each
    sample's DAC cost field (a sample with no drivable cell on the grid, after erosion by loss.field_margin, gets
    field_valid False); with `route_aux_points` > 0, the auxiliary head's route points."""

    def __init__(self, tokenizer: TrajectoryTokenizer, cfg: LossConfig, route_aux_points: int = 0,
                 route_spacing: float = 5.0):
        self.tokenizer, self.cfg = tokenizer, cfg
        self.rasterize = DrivableRasterizer(tokenizer) if cfg.use_field else None
        self.route_aux_points, self.route_spacing = route_aux_points, route_spacing

    def __call__(self, samples: Sequence[Sample]) -> SupervisedTargets:
        return targets_from_samples(samples, self.tokenizer, self.cfg, self.rasterize, self.route_aux_points,
                                    self.route_spacing)


def targets_from_samples(samples: Sequence[Sample], tokenizer: TrajectoryTokenizer, cfg: LossConfig,
                         rasterize: DrivableRasterizer | None = None, route_aux_points: int = 0,
                         route_spacing: float = 5.0) -> SupervisedTargets:
    xy = []
    for s in samples:
        e = np.asarray(s.expert)
        if e.shape != (FUTURE_STEPS, 3) or not np.isfinite(e).all():
            raise DataError(s.key, "expert", f"finite ({FUTURE_STEPS}, 3) x, y, heading, got shape {e.shape}")
        xy.append(e[:, :2])
    expert_xy = torch.from_numpy(np.stack(xy).astype(np.float32))
    tok = tokenizer.tokenize(expert_xy)
    cost = valid = None
    if cfg.use_field:
        rasterize = rasterize or DrivableRasterizer(tokenizer)
        rasters = [eroded_drivable(rasterize(s.map, s.key), tokenizer.resolution, cfg.field_margin)
                   for s in samples]
        valid = torch.tensor([r.any() for r in rasters])
        cost = torch.from_numpy(np.stack([
            dac_cost_field(r, tokenizer.resolution, cfg.r_dac, cfg.eps_safe) if r.any()
            else np.zeros(r.shape, np.float32)
            for r in rasters
        ]))
    route_xy = route_valid = None
    if route_aux_points:
        feats, on_route = zip(*(route_features(np.asarray(s.map.route, np.float64), route_aux_points, route_spacing)
                                for s in samples))
        route_xy = torch.from_numpy(np.stack(feats)[..., :2] * POSITION_SCALE)
        route_valid = torch.from_numpy(np.stack(on_route))
    return SupervisedTargets(expert_xy, tok.tokens, tok.clamped, cost, valid, route_xy, route_valid)


def route_aux_loss(predicted: torch.Tensor, route_xy: torch.Tensor, route_valid: torch.Tensor) -> torch.Tensor:
    """Huber loss (1 m: quadratic below, linear above) on the route points' x and y in metres, averaged over the
    points on the route; 0 where a batch has none."""
    per_point = F.huber_loss(predicted, route_xy.to(predicted.dtype), reduction="none", delta=1.0).sum(-1)
    return (per_point * route_valid).sum() / route_valid.sum().clamp(min=1)


class SupervisedObjective:
    """L_sup for one batch. The prompt is encoded once; the DLM block and the SAP block share its KV cache
    and go through the action pass together."""

    def __init__(self, tokenizer: TrajectoryTokenizer, cfg: LossConfig):
        self.tokenizer, self.cfg = tokenizer, cfg

    def __call__(self, model: Planner, inputs: PlannerInputs, targets: SupervisedTargets,
                 generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """-> {"loss", and per enabled term "dlm"/"sap"/"field"/"route_aux", "dlm_acc"/"sap_acc", "mask_rate",
        "sap_clamped"} (scalars). The route_aux term is on where the model has the auxiliary route head."""
        cfg, tok = self.cfg, self.tokenizer
        clean = targets.tokens
        b = clean.shape[0]
        blocks, out = [], {}
        if cfg.use_dlm or cfg.use_field:
            corrupted, masked, _ = mask_tokens(clean, tok.mask_id, generator)
            blocks.append(corrupted)
            out["mask_rate"] = masked.float().mean()
        if cfg.use_sap:
            perturbed_xy, _, _ = perturb(targets.expert_xy, cfg, generator)
            perturbed = tok.tokenize(perturbed_xy)
            blocks.append(perturbed.tokens)
            out["sap_clamped"] = perturbed.clamped.sum().float()
        if model.route_aux is None:
            cache = model.encode_prompt(inputs)
        else:
            if targets.route_xy is None or targets.route_valid is None:
                raise ValueError("model.route_aux_points is set but the targets carry no route points (build "
                                 "them with TargetBuilder and the model's route_aux_points)")
            cache, route_xy = model.encode_prompt_with_route_aux(inputs)
            out["route_aux"] = route_aux_loss(route_xy, targets.route_xy, targets.route_valid)
        rows = torch.arange(b, device=clean.device).repeat(len(blocks))
        logits = model.action_logits(cache, torch.cat(blocks), rows).split(b)

        loss = logits[0].new_zeros(())
        if cfg.use_dlm or cfg.use_field:
            dlm_logits = logits[0]
            if cfg.use_dlm:
                out["dlm"] = token_cross_entropy(dlm_logits, clean)
                out["dlm_acc"] = token_accuracy(dlm_logits, clean)
                loss = loss + out["dlm"]
            if cfg.use_field:
                if targets.cost is None or targets.field_valid is None:
                    raise ValueError("loss.use_field is on but the targets carry no cost field "
                                     "(build them with targets_from_samples and the same loss config)")
                out["field"] = field_loss(dlm_logits, targets.cost, targets.field_valid, tok)
                loss = loss + cfg.lambda_field * out["field"]
        if cfg.use_sap:
            out["sap"] = token_cross_entropy(logits[-1], clean)
            out["sap_acc"] = token_accuracy(logits[-1], clean)
            loss = loss + cfg.lambda_sap * out["sap"]
        if "route_aux" in out:
            loss = loss + cfg.lambda_route_aux * out["route_aux"]
        out["loss"] = loss
        return out
