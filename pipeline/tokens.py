"""BEV coordinate tokenizer: 8 waypoints <-> 16 tokens [x1, y1, ..., x8, y8] (paper §4.2).

One shared vocabulary: ids [0, n_x) are longitudinal bins, [n_x, n_x + n_y) lateral bins, and the last id is
[MASK]. A token's position decides its axis: even positions hold x tokens, odd positions y tokens, so the logits
of the wrong axis (and of [MASK]) are masked out (`position_vocab_mask`). Bins have a fixed resolution; a
coordinate outside the range is clamped to the edge bin and reported in the `clamped` mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pipeline.config import TokenConfig
from pipeline.scene import FUTURE_STEPS

ACTION_TOKENS = 2 * FUTURE_STEPS  # L = 16
GOAL_POSITIONS = (ACTION_TOKENS - 2, ACTION_TOKENS - 1)  # (x8, y8)
_STATIONARY_M = 1e-3  # consecutive waypoints closer than this keep the previous heading


@dataclass(frozen=True)
class Tokenized:
    tokens: torch.Tensor  # (..., 16) int64 vocabulary ids
    clamped: torch.Tensor  # (..., 16) bool: that coordinate was outside the token range

    @property
    def n_clamped(self) -> int:
        return int(self.clamped.sum())


class TrajectoryTokenizer:
    """Fixed-resolution x/y bins; bin i of an axis covers [lo + i*res, lo + (i+1)*res)."""

    def __init__(self, cfg: TokenConfig):
        self.resolution = cfg.resolution
        self.x_min, self.x_max = cfg.x_min, cfg.x_max
        self.y_min, self.y_max = cfg.y_min, cfg.y_max
        self.n_x, self.n_y = cfg.n_x, cfg.n_y
        self.x_offset, self.y_offset = 0, self.n_x
        self.mask_id = self.n_x + self.n_y
        self.vocab_size = self.n_x + self.n_y + 1

    # --- grid -------------------------------------------------------------------------------------------
    def x_centres(self) -> torch.Tensor:
        return self.x_min + (torch.arange(self.n_x, dtype=torch.float64) + 0.5) * self.resolution

    def y_centres(self) -> torch.Tensor:
        return self.y_min + (torch.arange(self.n_y, dtype=torch.float64) + 0.5) * self.resolution

    def position_vocab_mask(self) -> torch.Tensor:
        """(16, V) bool: the vocabulary ids a prediction at each action position may take."""
        valid = torch.zeros(ACTION_TOKENS, self.vocab_size, dtype=torch.bool)
        valid[0::2, self.x_offset : self.x_offset + self.n_x] = True
        valid[1::2, self.y_offset : self.y_offset + self.n_y] = True
        return valid

    # --- waypoints <-> tokens ---------------------------------------------------------------------------
    def tokenize(self, xy: torch.Tensor) -> Tokenized:
        """(..., 8, 2) metres -> tokens (..., 16) and the clamped mask."""
        xy = torch.as_tensor(xy)
        if xy.shape[-2:] != (FUTURE_STEPS, 2):
            raise ValueError(f"tokenize: expected waypoints of shape (..., {FUTURE_STEPS}, 2), got {tuple(xy.shape)}")
        xy = xy.to(torch.float64)
        ix = torch.floor((xy[..., 0] - self.x_min) / self.resolution).long()
        iy = torch.floor((xy[..., 1] - self.y_min) / self.resolution).long()
        clamped = torch.stack([(ix < 0) | (ix >= self.n_x), (iy < 0) | (iy >= self.n_y)], dim=-1)
        ix, iy = ix.clamp(0, self.n_x - 1), iy.clamp(0, self.n_y - 1)
        tokens = torch.stack([ix + self.x_offset, iy + self.y_offset], dim=-1)
        return Tokenized(tokens.flatten(-2), clamped.flatten(-2))

    def detokenize(self, tokens: torch.Tensor) -> torch.Tensor:
        """(..., 16) ids -> (..., 8, 2) bin centres (float32). Raises on [MASK] or a wrong-axis id."""
        tokens = torch.as_tensor(tokens)
        pair = tokens.reshape(*tokens.shape[:-1], FUTURE_STEPS, 2)
        ix, iy = pair[..., 0] - self.x_offset, pair[..., 1] - self.y_offset
        if bool(((ix < 0) | (ix >= self.n_x)).any()) or bool(((iy < 0) | (iy >= self.n_y)).any()):
            raise ValueError(
                "detokenize: expected x bins at even and y bins at odd positions (no [MASK]), "
                f"got ids outside [0, {self.n_x}) / [{self.n_x}, {self.n_x + self.n_y})"
            )
        x = self.x_min + (ix.to(torch.float32) + 0.5) * self.resolution
        y = self.y_min + (iy.to(torch.float32) + 0.5) * self.resolution
        return torch.stack([x, y], dim=-1)

    def to_poses(self, tokens: torch.Tensor) -> torch.Tensor:
        """(..., 16) ids -> (..., 8, 3) x, y, heading: what the PDM scorer takes."""
        xy = self.detokenize(tokens)
        return torch.cat([xy, headings_from_waypoints(xy).unsqueeze(-1)], dim=-1)

    # --- logits -> per-axis distributions ---------------------------------------------------------------
    def axis_log_probs(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 16, V) logits -> log p_x (..., 8, n_x) and log p_y (..., 8, n_y), each over its valid slice."""
        lx = logits[..., 0::2, self.x_offset : self.x_offset + self.n_x]
        ly = logits[..., 1::2, self.y_offset : self.y_offset + self.n_y]
        return torch.log_softmax(lx.float(), dim=-1), torch.log_softmax(ly.float(), dim=-1)

    def goal_log_posterior(self, logits: torch.Tensor) -> torch.Tensor:
        """(..., 16, V) logits -> (..., n_x, n_y) joint log p(x8, y8): the product of the two marginals at
        positions 14 and 15. Read from a pass over a fully masked action block, it is the goal posterior."""
        log_px, log_py = self.axis_log_probs(logits[..., list(GOAL_POSITIONS), :])
        return log_px[..., 0, :, None] + log_py[..., 0, None, :]


def non_goal_positions(device: torch.device | str | None = None) -> torch.Tensor:
    """(16,) bool: every action position but the goal's (x8, y8), built on the device (no host-to-device copy)."""
    return torch.arange(ACTION_TOKENS, device=device) < GOAL_POSITIONS[0]


def headings_from_waypoints(xy: torch.Tensor) -> torch.Tensor:
    """(..., K, 2) -> (..., K) heading at each waypoint from its neighbours: the chord from the previous to the
    next waypoint (the origin, the ego at t0 with heading 0, before the first), the last from its own step.
    Central chords are the tangent of a uniformly sampled arc; the one-sided step direction lags a turn by half
    a step, which costs the tokenized expert PDMS (docs/notes.md#the-expert-the-token-grid-and-navtest). Where
    the chord is shorter than 1 mm (the ego stands still) the previous heading carries over."""
    xy = torch.as_tensor(xy)
    pts = torch.cat([torch.zeros_like(xy[..., :1, :]), xy], dim=-2)  # origin, z_1 ... z_K
    ahead = torch.cat([pts[..., 2:, :], pts[..., -1:, :]], dim=-2)  # z_{i+1}, the last waypoint itself at the end
    d = ahead - pts[..., :-1, :]
    heading = torch.atan2(d[..., 1], d[..., 0])
    moving = torch.linalg.vector_norm(d, dim=-1) > _STATIONARY_M
    # Prepend the ego's own heading (0) as an always-valid step; carry the last valid index forward.
    heading = torch.cat([torch.zeros_like(heading[..., :1]), heading], dim=-1)
    moving = torch.cat([torch.ones_like(moving[..., :1]), moving], dim=-1)
    steps = torch.arange(heading.shape[-1], device=xy.device).expand_as(heading)
    source = torch.where(moving, steps, torch.zeros_like(steps)).cummax(dim=-1).values
    return heading.gather(-1, source)[..., 1:]
