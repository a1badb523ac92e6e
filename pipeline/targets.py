"""The supervised targets of a batch of Samples, built in the data loader: the expert's tokens, each sample's DAC
cost field on the token grid (eq. 11, from its drivable-area polygons) and, for the auxiliary route head, the
route points. The rasterizer tests cell centres coarse to fine; the cost field is a Euclidean distance transform
(docs/model.md says what they cost per sample).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
import torch
from scipy import ndimage

from pipeline.config import LossConfig
from pipeline.errors import DataError
from pipeline.losses import SupervisedTargets
from pipeline.model.inputs import POSITION_SCALE, route_features
from pipeline.scene import DRIVABLE_POLYGON_TYPES, FUTURE_STEPS, MapData, Sample
from pipeline.tokens import TrajectoryTokenizer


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
