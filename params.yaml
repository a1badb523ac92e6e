data:
  source: highway_env
  root: ''
  out: data/shards
  max_files: 0
  on_error: skip
  split: source
  samples_per_shard: 64
  processes: 0
  navsim_split: mini
  navsim_maps_root: ''
  navsim_test_fraction: 0.2
  highway_env:
    envs:
    - highway-v0
    - merge-v0
    - roundabout-v0
    - intersection-v0
    episodes_per_env: 8
    episode_seconds: 20.0
    seed: 0
    test_episodes_per_env: 2
    stride_s: 0.5
    map_step_m: 2.0
    max_lane_length_m: 50.0
    map_margin_m: 100.0
  commonroad:
    min_track_s: 5.5
    stride_s: 0.5
    smoothing_window: 9
    smoothing_order: 2
    derivative_window: 21
    test_locations:
    - USA_Peach
    test_window_fraction: 0.2
    radius_m: 100.0
  scenarionet:
    stride_s: 0.5
    test_fraction: 0.2
    test_locations: []
    radius_m: 100.0
    ego_at_rear_axle:
    - nuscenes
    retime_ego:
    - nuscenes
    can_hz: 50.0
    ignore_speed_limits:
    - nuscenes
    default_speed_limit_mps: 13.4
    default_lane_width_m: 3.5
  render:
    enabled: true
    width: 128
    height: 64
    fov_deg: 70.0
    camera_yaws_deg:
    - 55.0
    - 0.0
    - -55.0
    camera_height_m: 1.6
    camera_x_m: 1.5
    camera_pitch_deg: 0.0
    max_distance_m: 80.0
    supersample: 2
tokens:
  x_min: -6.0
  x_max: 130.0
  y_min: -32.0
  y_max: 32.0
  resolution: 0.25
model:
  size: tiny
  d_model: null
  n_layers: null
  n_heads: null
  ffn_hidden: null
  action_ffn_hidden: null
  vit_d_model: null
  vit_layers: null
  vit_heads: null
  vit_ffn_hidden: null
  patch_size: null
  camera_pool: null
  dropout: null
  image_height: null
  image_width: null
  instruction_tokens: null
  coordinate_frequencies: null
  coordinate_peak: null
  route_points: null
  route_spacing: null
  route_aux_points: null
  shared_ffn: null
loss:
  use_dlm: true
  use_sap: true
  use_field: true
  lambda_sap: 0.5
  lambda_field: 0.1
  beta_min: 0.7
  beta_max: 1.3
  alpha_max_deg: 8.0
  r_dac: 1.0
  eps_safe: 0.5
  field_margin: 0.0
  lambda_route_aux: 0.1
  dlm_positions: masked
  visible_weight: 0.1
  sap_goal: clean
  sap_scatter: 0.5
  sap_scatter_bins: 2.0
  lambda_self: 0.5
train:
  max_steps: 120
  batch_size: 16
  lr: 0.001
  weight_decay: 0.01
  warmup_steps: 20
  min_lr_ratio: 0.1
  accelerator: auto
  devices: auto
  num_nodes: 1
  strategy: auto
  backend: lightning
  workers: 1
  worker_cpus: 1.0
  worker_gpus: 0.0
  ray_address: ''
  stream_parts: 0
  mix: []
  precision: 32-true
  gradient_clip_val: 1.0
  checkpoint_every: 100
  log_every: 1
  val_every: 0
  val_batches: 0
  num_workers: 1
  torch_threads: 1
  shuffle_buffer: 512
  mirror_prob: 0.0
  seed: 0
  out: outputs/sft
  resume: ''
  overwrite: false
pdms:
  processes: 1
  scene_cache_size: 64
baselines:
  out: outputs/baselines
  max_samples: 0
decode:
  schedule: draft_edit
  n_goals: 1
  top_k: 256
  nms_radius_m: 1.2
  s_draft: 3
  k_edit: 2
  lite_k_edit: 1
  edit_threshold: 0.9
  temperature: 1.0
  greedy: true
  unmask_kernel: torch
eval:
  checkpoint: outputs/sft/last.ckpt
  out: outputs/evaluate
  label: SFT
  max_samples: 0
  stride: 1
  batch_size: 16
  best_of: 6
  figures: 4
  seed: 0
  bootstrap_resamples: 2000
  device: auto
  sweep: all
  sweep_samples: 64
  sweep_steps: 6
  sweep_radii:
  - 0.0
  - 0.6
  - 1.2
  - 2.4
  - 4.8
  navtest_filter: false
  filter_cv_max: 0.8
  filter_human_min: 0.8
rl:
  n_goals: 3
  drafts_per_goal: 2
  clip_eps: 0.2
  lambda_kl: 0.01
  credit_edit: true
  credit_goal: true
  edit_credit: decisions
  baseline: goal
  temperature: 1.0
  inner_steps: 2
  steps: 20
  scenes_per_step: 8
  lr: 3.0e-05
  weight_decay: 0.0
  grad_clip: 1.0
  seed: 0
  shuffle_buffer: 256
  checkpoint_every: 10
  resume: ''
  eval_samples: 32
  eval_sampled: true
  device: auto
  torch_threads: 0
  reward_workers: 2
  reward_worker_cpus: 1.0
  reward_chunk_scenes: 1
  reward_timeout_s: 300.0
  reward_start_timeout_s: 600.0
  reward_max_retries: 3
  rollout_workers: 0
  rollout_worker_cpus: 1.0
  rollout_timeout_s: 300.0
  rollout_start_timeout_s: 600.0
  rollout_max_retries: 3
  ray_address: ''
  checkpoint: outputs/sft/last.ckpt
  out: outputs/rl
  overwrite: false
export:
  checkpoint: outputs/sft/last.ckpt
  out: outputs/export
  check_scenes: 8
  n_goals: 6
  runtime: auto
  latency_scenes: 0
  latency_rounds: 3
  latency_warmup: 4
  latency_budget_ms:
    full: 370.0
    lite: 160.0
    average: 260.0
  parity_kv_max_abs_diff: 0.0001
  parity_logits_max_abs_diff: 0.001
  parity_plans_equal_min: 1.0
grid:
  name: default
  variants:
  - dlm
  - dacf
  - sap
  credits:
  - composed
  - draft
  seeds:
  - 0
  rl_from:
  - sap
  out: outputs/grid
  report: outputs/report
  cpus: 1.0
  gpus: 0.0
closed_loop:
  checkpoints:
  - outputs/grid/sft/sap-s0/last.ckpt
  - outputs/grid/rl/sap-composed-s0/last.ckpt
  labels:
  - SFT
  - RL
  traffic:
  - reactive
  schedules:
  - draft_edit
  - asd
  autoedit:
  - true
  - false
  episodes_per_env: 1
  strips: 2
  strip_frames: 6
  open_loop: true
  bootstrap_resamples: 2000
  seed: 0
  device: cpu
  torch_threads: 1
  processes: 2
  out: outputs/closed_loop
tracking:
  tracking_uri: ''
  experiment: reflectdrive2
  required: true
  timeout_s: 5
  tags: {}
