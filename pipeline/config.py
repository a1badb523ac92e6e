"""Typed schema for params.yaml (OmegaConf structured configs) and loading with dotlist overrides.

`load_config(["train.max_steps=10"])` = schema defaults <- params.yaml <- overrides. An unknown key or a value
of the wrong type raises ConfigError naming the key, the file and what was expected.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

DEFAULT_PARAMS = Path(__file__).resolve().parent.parent / "params.yaml"


@dataclass
class HighwayEnvConfig:
    envs: list[str] = field(default_factory=lambda: ["highway-v0", "merge-v0", "roundabout-v0", "intersection-v0"])
    episodes_per_env: int = 6
    episode_seconds: float = 14.0
    seed: int = 0
    test_episodes_per_env: int = 2  # the last episodes of each env form the test split


@dataclass
class CommonRoadConfig:
    min_track_s: float = 5.5  # history 1.5 s + expert 4 s
    stride_s: float = 0.5
    smoothing_window: int = 9  # Savitzky-Golay window (10 Hz samples) applied to NGSIM positions
    smoothing_order: int = 2
    test_locations: list[str] = field(default_factory=lambda: ["USA_Peach"])  # split by location prefix
    test_window_fraction: float = 0.2  # plus this share of each other location's traffic windows


@dataclass
class RenderConfig:
    enabled: bool = True
    width: int = 128
    height: int = 64
    fov_deg: float = 70.0
    camera_yaws_deg: list[float] = field(default_factory=lambda: [55.0, 0.0, -55.0])  # left-front, front, right-front
    camera_height_m: float = 1.6
    max_distance_m: float = 80.0


@dataclass
class DataConfig:
    source: str = "highway_env"  # highway_env | commonroad | navsim
    root: str = ""  # input folder for commonroad / navsim
    out: str = "data/shards"
    max_files: int = 0  # 0 = all
    on_error: str = "skip"  # skip | raise
    samples_per_shard: int = 256
    navsim_split: str = "mini"
    highway_env: HighwayEnvConfig = field(default_factory=HighwayEnvConfig)
    commonroad: CommonRoadConfig = field(default_factory=CommonRoadConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


@dataclass
class TokenConfig:
    x_min: float = -10.0
    x_max: float = 90.0
    y_min: float = -30.0
    y_max: float = 30.0
    resolution: float = 0.25  # metres per bin, both axes


@dataclass
class ModelConfig:
    size: str = "tiny"  # tiny | paper | custom (custom uses the fields below as given)
    d_model: int = 0  # 0 = from the size preset
    n_layers: int = 0
    n_heads: int = 0
    ffn_hidden: int = 0
    action_ffn_hidden: int = 0
    vit_d_model: int = 0
    vit_layers: int = 0
    vit_heads: int = 0
    patch_size: int = 0
    dropout: float = 0.0


@dataclass
class LossConfig:
    use_dlm: bool = True
    use_sap: bool = True
    use_field: bool = True
    lambda_sap: float = 0.5
    lambda_field: float = 0.1
    beta_min: float = 0.7
    beta_max: float = 1.3
    alpha_max_deg: float = 8.0
    r_dac: float = 1.0  # cost per metre outside the drivable area
    eps_safe: float = 0.5  # metres of tolerance band


@dataclass
class TrainConfig:
    max_steps: int = 300
    batch_size: int = 32
    lr: float = 3.0e-4
    weight_decay: float = 0.01
    warmup_steps: int = 20
    accelerator: str = "auto"
    devices: str = "auto"
    num_nodes: int = 1
    strategy: str = "auto"  # auto | ddp | ...
    precision: str = "32-true"
    gradient_clip_val: float = 1.0
    checkpoint_every: int = 100
    num_workers: int = 0
    shuffle_buffer: int = 512
    seed: int = 0
    out: str = "outputs/sft"
    resume: str = ""  # checkpoint path, or "last" to continue out/last.ckpt


@dataclass
class PDMSConfig:
    processes: int = 1  # parallel processes when scoring many scenes


@dataclass
class DecodeConfig:
    n_goals: int = 1
    top_k: int = 16
    nms_radius_m: float = 1.2
    s_draft: int = 3
    k_edit: int = 2
    edit_threshold: float = 0.9  # commit replacements at non-goal positions whose current token has p < this
    temperature: float = 1.0
    greedy: bool = True


@dataclass
class EvalConfig:
    checkpoint: str = "outputs/sft/last.ckpt"
    out: str = "outputs/evaluate"
    max_samples: int = 0  # 0 = the whole test split
    best_of: int = 6
    figures: int = 4


@dataclass
class RLConfig:
    n_goals: int = 3
    drafts_per_goal: int = 2
    clip_eps: float = 0.2
    lambda_kl: float = 0.01
    credit_edit: bool = True  # False: drafting-only credit (the ablation)
    inner_steps: int = 2
    steps: int = 30
    scenes_per_step: int = 8
    lr: float = 1.0e-5
    reward_workers: int = 2
    ray_address: str = ""  # empty: RAY_ADDRESS or a local ray.init()
    checkpoint: str = "outputs/sft/last.ckpt"
    out: str = "outputs/rl"


@dataclass
class TrackingConfig:
    tracking_uri: str = ""  # empty: MLFLOW_TRACKING_URI or sqlite:///mlruns.db in the repo
    experiment: str = "reflectdrive2"


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    tokens: TokenConfig = field(default_factory=TokenConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    pdms: PDMSConfig = field(default_factory=PDMSConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    rl: RLConfig = field(default_factory=RLConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)


class ConfigError(ValueError):
    pass


def _merge(base: DictConfig, other: Any, origin: str) -> DictConfig:
    try:
        return OmegaConf.merge(base, other)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or "?"
        raise ConfigError(f"{origin}: bad setting '{key}': {str(e).splitlines()[0]}") from None


def load_config(overrides: list[str] | None = None, path: str | Path | None = DEFAULT_PARAMS) -> Config:
    """Schema defaults, then params.yaml (if path is given and exists), then `key=value` overrides."""
    cfg = OmegaConf.structured(Config)
    if path is not None and Path(path).exists():
        try:
            loaded = OmegaConf.load(path)
        except Exception as e:  # yaml syntax errors come from several libraries
            raise ConfigError(f"{path}: not valid YAML: {e}") from None
        cfg = _merge(cfg, loaded, str(path))
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override '{item}': expected key=value")
        cfg = _merge(cfg, OmegaConf.from_dotlist([item]), f"override '{item}'")
    OmegaConf.set_readonly(cfg, True)
    return cfg  # type: ignore[return-value]


def to_dict(cfg: Config) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[arg-type,return-value]


def flat_params(cfg: Config | dict, prefix: str = "") -> dict[str, Any]:
    """Flattened `a.b.c: value` view, for MLflow params."""
    d = cfg if isinstance(cfg, dict) else to_dict(cfg)
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flat_params(v, name + "."))
        else:
            out[name] = v
    return out
