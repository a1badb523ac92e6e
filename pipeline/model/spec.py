"""Model sizes: the `tiny` and `paper` presets and the resolved, validated spec the modules are built from."""

from __future__ import annotations

from dataclasses import dataclass, fields

from pipeline.config import ModelConfig
from pipeline.scene import HISTORY_STEPS

N_FRAMES, N_CAMERAS = 2, 3  # (t0 - 0.5 s, t0) x (left-front, front, right-front)

# Fields a preset fills where the config leaves 0.
PRESETS: dict[str, dict[str, int]] = {
    # Trains on a 2-core CPU in minutes.
    "tiny": dict(
        d_model=128, n_layers=4, n_heads=4, ffn_hidden=512, action_ffn_hidden=128,
        vit_d_model=64, vit_layers=2, vit_heads=4, vit_ffn_hidden=256, patch_size=16, camera_pool=2,
    ),
    # Paper §5: a 0.7B backbone (full FFN 4096, action-expert FFN cut to 1024) and a 0.1B ViT (ViT-B/16).
    "paper": dict(
        d_model=1536, n_layers=22, n_heads=12, ffn_hidden=4096, action_ffn_hidden=1024,
        vit_d_model=768, vit_layers=12, vit_heads=12, vit_ffn_hidden=3072, patch_size=16, camera_pool=1,
    ),
}


@dataclass(frozen=True)
class ModelSpec:
    d_model: int
    n_layers: int
    n_heads: int
    ffn_hidden: int
    action_ffn_hidden: int
    vit_d_model: int
    vit_layers: int
    vit_heads: int
    vit_ffn_hidden: int
    patch_size: int
    camera_pool: int
    dropout: float
    image_height: int
    image_width: int
    instruction_tokens: int
    coordinate_frequencies: int
    coordinate_peak: bool
    route_points: int
    route_spacing: float
    route_aux_points: int

    @property
    def patch_grid(self) -> tuple[int, int]:
        return self.image_height // self.patch_size, self.image_width // self.patch_size

    @property
    def patches_per_image(self) -> int:
        return self.patch_grid[0] * self.patch_grid[1]

    @property
    def camera_tokens(self) -> int:
        """Backbone tokens per scene from the cameras: ViT patches average-pooled camera_pool x camera_pool."""
        return N_FRAMES * N_CAMERAS * self.patches_per_image // self.camera_pool**2

    @property
    def prompt_length(self) -> int:
        """Camera tokens, instruction tokens, one ego-state token per history frame, then the route points."""
        return self.camera_tokens + self.instruction_tokens + HISTORY_STEPS + self.route_points


def resolve_spec(cfg: ModelConfig) -> ModelSpec:
    """Fill zeros from the preset named by `model.size` (`custom`: every field must be set) and validate."""
    if cfg.size not in (*PRESETS, "custom"):
        raise ValueError(f"model.size: expected one of {[*PRESETS, 'custom']}, got '{cfg.size}'")
    preset = PRESETS.get(cfg.size, {})
    values = {}
    for f in fields(ModelSpec):
        v = getattr(cfg, f.name)
        if f.name in PRESETS["tiny"] and v == 0:
            if not preset:
                raise ValueError(f"model.{f.name}: expected a positive value with model.size=custom, got 0")
            v = preset[f.name]
        values[f.name] = v
    spec = ModelSpec(**values)
    for name, value in values.items():
        if name not in ("dropout", "coordinate_frequencies", "coordinate_peak", "route_points",
                        "route_aux_points") and value <= 0:
            raise ValueError(f"model.{name}: expected a positive value, got {value}")
    if spec.coordinate_frequencies < 0:
        raise ValueError(f"model.coordinate_frequencies: expected >= 0 (0 = plain embedding and head), "
                         f"got {spec.coordinate_frequencies}")
    for name, zero in (("route_points", "no route tokens"), ("route_aux_points", "no auxiliary route head")):
        if values[name] < 0:
            raise ValueError(f"model.{name}: expected >= 0 (0 = {zero}), got {values[name]}")
    if not 0.0 <= spec.dropout < 1.0:
        raise ValueError(f"model.dropout: expected a probability in [0, 1), got {spec.dropout}")
    for d_name, h_name in (("d_model", "n_heads"), ("vit_d_model", "vit_heads")):
        d, h = values[d_name], values[h_name]
        if d % h:
            raise ValueError(f"model.{d_name} ({d}): expected a multiple of model.{h_name} ({h})")
    for side in ("image_height", "image_width"):
        if getattr(spec, side) % (spec.patch_size * spec.camera_pool):
            raise ValueError(f"model.{side} ({getattr(spec, side)}): expected a multiple of model.patch_size x "
                             f"model.camera_pool ({spec.patch_size} x {spec.camera_pool})")
    return spec
