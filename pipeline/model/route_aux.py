"""Auxiliary route head, for training only: the route centreline ahead regressed from the prompt embeddings.

The camera-only prompt (cameras, instruction, ego state) has to carry the lane geometry that route tokens would
hand the model directly (on NGSIM the route-token planner scored higher, docs/notes.md#route-tokens). This head asks the
embeddings for it: K learned queries attend over the embedded prompt tokens (no backbone layer in between, so the
geometry has to be in the camera tokens themselves, next to the instruction's intent) and each regresses one
route point, in metres in the ego frame, as an offset from the straight road ahead (point k at k * spacing
metres on the x axis), so that the loss starts at the route's curvature rather than its length. The loss
(pipeline.losses.route_aux_loss) is a Huber loss over the points that lie on the route. Plans never read the
head: inference and the exported graphs are unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

from pipeline.model.inputs import POSITION_SCALE


class RouteAuxHead(nn.Module):
    def __init__(self, d_model: int, n_heads: int, points: int, spacing: float):
        super().__init__()
        straight = torch.zeros(points, 2)
        straight[:, 0] = spacing * torch.arange(points)
        self.register_buffer("straight", straight, persistent=False)
        self.queries = nn.Parameter(torch.randn(points, d_model) * 0.02)
        self.attn = nn.MultiheadAttention(d_model, n_heads, batch_first=True)
        self.norm = nn.LayerNorm(d_model)
        self.out = nn.Sequential(nn.Linear(d_model, d_model), nn.GELU(), nn.Linear(d_model, 2))

    def forward(self, prompt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Prompt embeddings (B, P, d) and their validity (B, P) -> route points (B, K, 2) in metres."""
        queries = self.queries.expand(prompt.shape[0], -1, -1).to(prompt.dtype)
        h, _ = self.attn(queries, prompt, prompt, key_padding_mask=~valid, need_weights=False)
        return self.straight.to(prompt.dtype) + self.out(self.norm(h + queries)) * POSITION_SCALE
