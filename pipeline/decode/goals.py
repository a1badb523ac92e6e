"""Decision (paper §4.2): goal hypotheses from the goal posterior by top-k sampling and NMS in BEV.

The posterior is the joint p(x8, y8) over the token grid. Its `top_k` most probable cells form the candidate
pool. The pool is visited in an order -- by probability (greedy), or sampled without replacement from the
tempered posterior restricted to the pool (Gumbel-top-k) -- and greedy non-maximum suppression keeps a
candidate unless it lies closer than `nms_radius_m` to one already kept, until `n_goals` are kept.
Kept goals are returned most confident (highest posterior) first, so goal 0 is the single-trajectory mode's
goal. A scene whose pool runs out before `n_goals` survive gets invalid slots, filled with goal 0 so that
every scene decodes the same number of rows (static shapes, no host sync).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pipeline.decode.policy import Sampling, gumbel_like
from pipeline.tokens import TrajectoryTokenizer


@dataclass(frozen=True)
class Goals:
    tokens: torch.Tensor  # (B, N_g, 2) int64: the (x8, y8) token ids
    xy: torch.Tensor  # (B, N_g, 2) float32: the cell centres in metres
    log_prob: torch.Tensor  # (B, N_g) float32: log posterior of the cell
    valid: torch.Tensor  # (B, N_g) bool: a goal survived NMS in this slot (invalid slots repeat goal 0)

    @property
    def n_goals(self) -> int:
        return self.tokens.shape[1]


def check_goal_settings(n_goals: int, top_k: int, nms_radius_m: float, cells: int) -> None:
    if n_goals < 1:
        raise ValueError(f"decode.n_goals: expected >= 1, got {n_goals}")
    if not n_goals <= top_k <= cells:
        raise ValueError(f"decode.top_k: expected n_goals ({n_goals}) <= top_k <= the {cells} goal cells, "
                         f"got {top_k}")
    if nms_radius_m < 0:
        raise ValueError(f"decode.nms_radius_m: expected >= 0 metres, got {nms_radius_m}")


def nms(xy: torch.Tensor, order_scores: torch.Tensor, n_keep: int, radius: float
        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy NMS, batched: xy (B, K, 2), order_scores (B, K) (higher is visited first) -> the kept candidates'
    indices (B, n_keep) in the order kept, and which slots hold one (B, n_keep). A candidate is suppressed by
    a kept one closer than `radius`. n_keep argmax passes, no per-candidate loop and no host sync."""
    b, k, _ = xy.shape
    alive = torch.ones(b, k, dtype=torch.bool, device=xy.device)
    kept, valid = [], []
    for _ in range(n_keep):
        pick = order_scores.masked_fill(~alive, float("-inf")).argmax(dim=1)  # (B,)
        ok = alive.gather(1, pick[:, None])[:, 0]
        centre = xy.gather(1, pick[:, None, None].expand(b, 1, 2))  # (B, 1, 2)
        near = torch.linalg.vector_norm(xy - centre, dim=-1) < radius
        near.scatter_(1, pick[:, None], True)
        alive = alive & ~(near & ok[:, None])
        kept.append(pick)
        valid.append(ok)
    return torch.stack(kept, dim=1), torch.stack(valid, dim=1)


def propose_goals(log_posterior: torch.Tensor, tokenizer: TrajectoryTokenizer, n_goals: int, top_k: int,
                  nms_radius_m: float, sampling: Sampling) -> Goals:
    """(B, n_x, n_y) log p(x8, y8) -> up to n_goals goals per scene (see the module docstring)."""
    b, n_x, n_y = log_posterior.shape
    check_goal_settings(n_goals, top_k, nms_radius_m, n_x * n_y)
    logp, cell = log_posterior.float().flatten(1).topk(top_k, dim=1)  # (B, K), sorted by probability
    ix, iy = cell // n_y, cell % n_y
    xs = tokenizer.x_centres().to(device=logp.device, dtype=torch.float32)
    ys = tokenizer.y_centres().to(device=logp.device, dtype=torch.float32)
    xy = torch.stack([xs[ix], ys[iy]], dim=-1)
    order = logp if sampling.greedy else logp / sampling.temperature + gumbel_like(logp, sampling.generator)
    kept, valid = nms(xy, order, n_goals, nms_radius_m)
    # Most confident first; invalid slots last, then overwritten with goal 0.
    kept_logp = logp.gather(1, kept)
    rank = torch.where(valid, kept_logp, torch.full_like(kept_logp, float("-inf"))).argsort(
        dim=1, descending=True, stable=True)
    kept, valid = kept.gather(1, rank), valid.gather(1, rank)
    kept = torch.where(valid, kept, kept[:, :1])
    tokens = torch.stack([ix.gather(1, kept) + tokenizer.x_offset, iy.gather(1, kept) + tokenizer.y_offset], -1)
    return Goals(tokens=tokens, xy=xy.gather(1, kept[..., None].expand(b, n_goals, 2)),
                 log_prob=logp.gather(1, kept), valid=valid)
