"""Typed schema for params.yaml (OmegaConf structured configs) and loading with dotlist overrides.

`load_config(["train.max_steps=10"])` = schema defaults <- params.yaml <- overrides. An unknown key or a value
of the wrong type raises ConfigError naming the key, the file and what was expected.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pipeline.errors import ConfigError

DEFAULT_PARAMS = Path(__file__).resolve().parent.parent / "params.yaml"


@dataclass
class HighwayEnvConfig:
    envs: list[str] = field(default_factory=lambda: ["highway-v0", "merge-v0", "roundabout-v0", "intersection-v0"])
    episodes_per_env: int = 8
    episode_seconds: float = 20.0
    seed: int = 0
    test_episodes_per_env: int = 2  # the last episodes of each env form the test split
    stride_s: float = 0.5  # one sample every stride_s of each episode
    map_step_m: float = 2.0  # lane centrelines and boundaries sampled every map_step_m along the lane
    max_lane_length_m: float = 50.0  # longer highway-env lanes are cut into map lanes of at most this length
    map_margin_m: float = 100.0  # the map keeps the roads within this distance of the recorded traffic


@dataclass
class CommonRoadConfig:
    min_track_s: float = 5.5  # history 1.5 s + expert 4 s
    stride_s: float = 0.5
    smoothing_window: int = 9  # Savitzky-Golay window (10 Hz samples) applied to NGSIM positions
    smoothing_order: int = 2
    derivative_window: int = 21  # wider window for velocity, acceleration and heading (9 leaves p99 |a| ~6 m/s2)
    test_locations: list[str] = field(default_factory=lambda: ["USA_Peach"])  # split by location prefix
    test_window_fraction: float = 0.2  # plus this share of each other location's traffic windows
    radius_m: float = 100.0  # agents and map objects kept within this distance of the ego (NAVSIM: 100 m)


@dataclass
class RenderConfig:
    enabled: bool = True
    width: int = 128
    height: int = 64
    fov_deg: float = 70.0
    camera_yaws_deg: list[float] = field(default_factory=lambda: [55.0, 0.0, -55.0])  # left-front, front, right-front
    camera_height_m: float = 1.6
    camera_x_m: float = 1.5  # mounting point ahead of the rear axle
    camera_pitch_deg: float = 0.0  # downward tilt
    max_distance_m: float = 80.0
    supersample: int = 2  # drawn at this multiple of the resolution, then box-filtered (anti-aliasing)


@dataclass
class DataConfig:
    source: str = "highway_env"  # highway_env | commonroad | navsim
    root: str = ""  # input folder for commonroad / navsim
    out: str = "data/shards"
    max_files: int = 0  # 0 = all
    on_error: str = "skip"  # skip | raise
    samples_per_shard: int = 64  # several shards per split even for the default data: workers and ranks split by shard
    processes: int = 0  # worker processes for prepare; 0 = one per available CPU core, 1 = in-process
    navsim_split: str = "mini"  # OpenScene split folder(s) under navsim_logs/, comma-separated ("trainval,test")
    navsim_maps_root: str = ""  # nuPlan maps root (NUPLAN_MAPS_ROOT); empty = <root>/maps
    navsim_test_fraction: float = 0.2  # with one split: share of its logs (by log-name hash) that form the test split
    highway_env: HighwayEnvConfig = field(default_factory=HighwayEnvConfig)
    commonroad: CommonRoadConfig = field(default_factory=CommonRoadConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


@dataclass
class TokenConfig:
    # Ego frame at t0, 4 s horizon. Measured expert endpoints: NGSIM x <= 72 m, |y| <= 20 m (Lankershim turns);
    # highway-env x <= 97 m (highway), |y| <= 28.6 m (intersection turns); NGSIM's top speed, 29 m/s, is 116 m.
    # SAP's beta up to 1.3 and alpha up to 8 deg move those further out; x < 0 only for a stopped ego's jitter.
    x_min: float = -6.0
    x_max: float = 130.0
    y_min: float = -32.0
    y_max: float = 32.0
    resolution: float = 0.25  # metres per bin, both axes; each range must be a whole number of bins


@dataclass
class ModelConfig:
    size: str = "tiny"  # tiny | paper | custom (custom uses the fields below as given)
    d_model: int = 0  # 0 = from the size preset
    n_layers: int = 0
    n_heads: int = 0
    ffn_hidden: int = 0  # full FFN of prompt tokens
    action_ffn_hidden: int = 0  # compact action-expert FFN of the 16 action tokens (paper: 4096 -> 1024)
    vit_d_model: int = 0
    vit_layers: int = 0
    vit_heads: int = 0
    vit_ffn_hidden: int = 0
    patch_size: int = 0
    camera_pool: int = 0  # average-pool ViT patch tokens k x k before the backbone (fewer prompt tokens)
    dropout: float = 0.0
    image_height: int = 64  # camera images the ViT takes; must match the shards' cameras (data.render)
    image_width: int = 128
    instruction_tokens: int = 16  # instruction words kept (padded / truncated to this many)
    # Fourier features of each bin centre in the action embedding and head (pipeline.model.coordinates); 0 = off
    coordinate_frequencies: int = 32
    coordinate_peak: bool = True  # a regressed Gaussian peak over each axis's bins in the head; false = off
    # Route tokens in the prompt (0 = off, the paper's camera-only prompt): this many points along the sample's route
    # centreline (map.route, which NAVSIM and PDM-Closed also use), route_spacing metres apart from the ego onward.
    route_points: int = 0
    route_spacing: float = 5.0
    # A training-only auxiliary head (pipeline.model.route_aux): this many route centreline points, route_spacing
    # metres apart, regressed from the prompt embeddings (cameras, instruction, ego; no route tokens), so that the
    # camera encoder learns the lane geometry the route tokens would give. 0 = off (the paper); plans never read it.
    route_aux_points: int = 0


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
    # Metres the drivable area is eroded by before eq. 11 (0 = the paper's field on the plan's centre points).
    # About the ego's half-width (the Pacifica's 1.15 m; NGSIM's vehicles 1.04 m at the median) makes the cost
    # grow with how far the ego's side overhangs the edge rather than its centre.
    field_margin: float = 0.0
    # weight of the auxiliary route loss where model.route_aux_points > 0 (on NGSIM at 2,500 steps, 1.0 let the
    # term outweigh the others and cost 1.5 PDMS against 0.1)
    lambda_route_aux: float = 0.1


@dataclass
class TrainConfig:
    max_steps: int = 300  # optimizer steps (the default data/shards run takes a few minutes on a 2-core CPU)
    batch_size: int = 16  # samples per step and per device
    lr: float = 1.0e-3  # AdamW peak learning rate (the tiny model with coordinate features: 1e-3 beat 3e-4 on NGSIM)
    weight_decay: float = 0.01  # on weight matrices and embeddings, not on biases and norms
    warmup_steps: int = 20  # linear warmup, then cosine decay to min_lr_ratio * lr at max_steps
    min_lr_ratio: float = 0.1
    accelerator: str = "auto"  # Lightning: auto | cpu | gpu | ...
    devices: str = "auto"  # Lightning: auto | a count ("2") | ids ("0,1")
    num_nodes: int = 1
    strategy: str = "auto"  # auto | ddp | ... (Lightning strategy names)
    precision: str = "32-true"  # Lightning: 32-true | bf16-mixed | 16-mixed
    gradient_clip_val: float = 1.0  # clip the gradient norm to this; 0 = off
    checkpoint_every: int = 100  # steps between checkpoints (out/checkpoints/step-NNNNNN.ckpt and out/last.ckpt)
    log_every: int = 1  # steps between MLflow metric rows
    val_every: int = 0  # steps between validations on the test split during training; 0 = only at the end
    val_batches: int = 0  # batches per validation during training; 0 = the whole test split (the end: always whole)
    num_workers: int = 1  # DataLoader worker processes per device (each needs its own train shard); 0 = in-process
    # torch intra-op CPU threads of the training process (0 = torch's default, one per core). 1 suits a small CPU,
    # where the loader workers take the other cores (on 2 busy cores, 2 threads made tiny's steps 4x slower).
    torch_threads: int = 1
    shuffle_buffer: int = 512
    mirror_prob: float = 0.0  # each train sample reflected left-right with this probability (pipeline.training.mirror)
    seed: int = 0  # data order and every random draw are functions of (seed, step, rank): resumes are exact
    out: str = "outputs/sft"
    resume: str = ""  # checkpoint path, or "last" to continue out/last.ckpt


@dataclass
class PDMSConfig:
    processes: int = 1  # parallel processes when scoring many scenes
    scene_cache_size: int = 64  # scenes (with their PDM-Closed rollout) a Scorer keeps for repeated calls


@dataclass
class BaselinesConfig:
    out: str = "outputs/baselines"
    max_samples: int = 0  # 0 = the whole test split


@dataclass
class DecodeConfig:
    n_goals: int = 1  # goals kept after NMS (1: the single-trajectory mode, the most confident goal)
    top_k: int = 256  # candidate pool: the top_k most probable goal cells (0.25 m bins: 256 cover ~16 m^2)
    nms_radius_m: float = 1.2  # a candidate closer than this to a kept goal is suppressed
    s_draft: int = 3  # parallel drafting steps (1 ... 14)
    k_edit: int = 2  # AutoEdit rounds
    edit_threshold: float = 0.9  # commit replacements at non-goal positions whose current token has p < this
    temperature: float = 1.0  # of the sampling policy (goals, drafting, AutoEdit) when greedy is off
    greedy: bool = True  # False: sample every step from softmax(logits / temperature)


@dataclass
class EvalConfig:
    checkpoint: str = "outputs/sft/last.ckpt"
    out: str = "outputs/evaluate"
    label: str = "SFT"  # the checkpoint's training regime, naming the planner's rows of the table
    max_samples: int = 0  # 0 = the whole test split
    stride: int = 1  # every stride-th test sample (a subset spread over the split's logs and locations)
    batch_size: int = 16  # scenes planned together (each with best_of goals); <= pdms.scene_cache_size
    best_of: int = 6  # goals decoded per scene; goal 0 gives the single-trajectory rows, all give best-of-N
    figures: int = 4  # scenes per qualitative figure
    seed: int = 0  # of the sampling generator when decode.greedy is off, and of the bootstrap
    bootstrap_resamples: int = 2000  # resamples of the PDMS-difference intervals (over egos); 0 = none
    device: str = "auto"  # auto (cuda when available) | cpu | cuda | cuda:N
    sweep: str = "all"  # none | draft_edit | goals | all: the inference-budget sweeps (paper Figs. 6-7)
    sweep_samples: int = 64  # test samples the sweeps use (the first ones; 0 = the same as the evaluation)
    sweep_steps: int = 6  # draft_edit: S_draft = 1 ... this, K = 0 ... this
    sweep_radii: list[float] = field(default_factory=lambda: [0.0, 0.6, 1.2, 2.4, 4.8])  # goals: NMS radii (m)


@dataclass
class RLConfig:
    n_goals: int = 3  # N_g goals per scene (top-k + NMS with decode.top_k, decode.nms_radius_m), sampled
    drafts_per_goal: int = 2  # I sampled drafts per goal: G = n_goals * drafts_per_goal rollouts per scene
    clip_eps: float = 0.2
    lambda_kl: float = 0.01  # weight of the k3 KL estimate against the frozen reference (the SFT checkpoint)
    credit_edit: bool = True  # False: drafting-only credit (the ablation)
    credit_goal: bool = True  # the decision (goal tokens unmasked from the all-[MASK] block) as transition 0
    baseline: str = "goal"  # goal: goal step vs the scene, later steps vs their goal's drafts; group: eq. 16 for all
    temperature: float = 1.0  # of the rollout policy (goals, drafting, AutoEdit); ratios and the KL are under it
    inner_steps: int = 2  # optimisation epochs over each batch of rollouts (the first one at ratio 1)
    steps: int = 30  # RL steps: rollouts of scenes_per_step train scenes, then inner_steps updates
    scenes_per_step: int = 8
    lr: float = 3.0e-5  # AdamW, constant
    weight_decay: float = 0.0
    grad_clip: float = 1.0  # gradient-norm clip; 0 = off
    seed: int = 0  # scene order and rollout sampling are functions of (seed, step): resumes are exact
    shuffle_buffer: int = 256
    checkpoint_every: int = 10  # steps between writes of out/last.ckpt (and always at the end)
    resume: str = ""  # "last" (out/last.ckpt) or a checkpoint path: continue that run
    eval_samples: int = 32  # first test samples scored (greedy, eval.best_of goals) before and after; 0 = all
    device: str = "auto"  # auto (cuda when available) | cpu | cuda | cuda:N
    torch_threads: int = 0  # trainer's CPU threads; 0 = the CPUs the reward workers leave free (at least 1)
    reward_workers: int = 2
    reward_worker_cpus: float = 1.0  # Ray CPUs each reward actor reserves
    reward_chunk_scenes: int = 1  # scenes (each with its G candidates) per actor call
    reward_timeout_s: float = 300.0  # a call running longer counts as a hung worker: killed, replaced, retried
    reward_start_timeout_s: float = 600.0  # workers must be up by then (a cluster may have to add nodes first)
    reward_max_retries: int = 3  # retries of one chunk after its worker died or hung, then the step fails
    ray_address: str = ""  # RAY_ADDRESS wins; empty: a `ray start` cluster on this machine, else a local ray.init()
    checkpoint: str = "outputs/sft/last.ckpt"
    out: str = "outputs/rl"


@dataclass
class ExportConfig:
    checkpoint: str = "outputs/sft/last.ckpt"
    out: str = "outputs/export"  # prompt.onnx, actions.onnx and parity.json
    check_scenes: int = 8  # first test scenes the exported graphs are checked on against the checkpoint
    n_goals: int = 6  # goals per scene in the parity check's plans (every goal's draft and AutoEdit compared)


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
    baselines: BaselinesConfig = field(default_factory=BaselinesConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    rl: RLConfig = field(default_factory=RLConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)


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


def decode_config(base: DecodeConfig, **changes) -> DecodeConfig:
    """A copy of a decode config (a dataclass or a read-only OmegaConf node) with some fields changed."""
    values = OmegaConf.to_container(base) if OmegaConf.is_config(base) else asdict(base)
    return DecodeConfig(**{**values, **changes})


def config_from_dict(values: dict, source: str = "config") -> Config:
    """A plain dict (as `to_dict` writes it) -> the validated, read-only Config; `source` names it in errors."""
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(Config), values)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or "?"
        raise ValueError(f"{source}: config setting '{key}' does not fit the current schema: "
                         f"{str(e).splitlines()[0]}") from None
    OmegaConf.set_readonly(cfg, True)
    return cfg  # type: ignore[return-value]
