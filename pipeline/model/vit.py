"""Camera encoder: one ViT over the 6 images (3 cameras x 2 frames) attending jointly, with patch-position,
camera and time embeddings; its patch tokens optionally pooled, then projected into the backbone width."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pipeline.model.layers import GeluMLP, SelfAttention
from pipeline.model.spec import N_CAMERAS, N_FRAMES, ModelSpec


class ViTBlock(nn.Module):
    def __init__(self, d: int, heads: int, hidden: int, dropout: float):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = SelfAttention(d, heads, dropout, bias=True)
        self.mlp = GeluMLP(d, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class CameraEncoder(nn.Module):
    def __init__(self, spec: ModelSpec):
        super().__init__()
        d = spec.vit_d_model
        self.patch = nn.Conv2d(3, d, kernel_size=spec.patch_size, stride=spec.patch_size)
        self.patch_pos = nn.Parameter(torch.zeros(spec.patches_per_image, d))
        self.camera_emb = nn.Parameter(torch.zeros(N_CAMERAS, d))
        self.time_emb = nn.Parameter(torch.zeros(N_FRAMES, d))
        self.blocks = nn.ModuleList(
            ViTBlock(d, spec.vit_heads, spec.vit_ffn_hidden, spec.dropout) for _ in range(spec.vit_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.grid, self.pool = spec.patch_grid, spec.camera_pool
        self.proj = nn.Linear(d, spec.d_model)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 2, 3, 3, H, W) float -> (B, spec.camera_tokens, d_model), ordered frame, camera, then patch
        (row-major; average-pooled camera_pool x camera_pool)."""
        b, t, c = images.shape[:3]
        x = self.patch(images.flatten(0, 2)).flatten(2).transpose(1, 2)  # (B*6, P, d)
        x = x.unflatten(0, (b, t, c)) + self.patch_pos
        x = x + self.camera_emb[None, None, :, None] + self.time_emb[None, :, None, None]
        x = x.flatten(1, 3)
        for block in self.blocks:
            x = block(x)
        x = self.norm(x)
        if self.pool > 1:
            gh, gw = self.grid
            x = x.view(b * t * c, gh, gw, -1).permute(0, 3, 1, 2)
            x = F.avg_pool2d(x, self.pool).flatten(2).transpose(1, 2).reshape(b, -1, x.shape[1])
        return self.proj(x)
