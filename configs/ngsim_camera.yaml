# Recipe: the camera-only planner on NGSIM (the paper's prompt: cameras, instruction words, ego state), trained with
# the footprint field (loss.field_margin about the ego's half-width; docs/model.md).
#   python -m stages.prepare configs/ngsim_camera.yaml data.root=/path/to/commonroad_ngsim
#   python -m stages.sft configs/ngsim_camera.yaml          (then stages.evaluate, stages.rl, stages.export alike)
# Layered over params.yaml; key=value overrides after it win (train.max_steps=6000 train.resume=last).
data:
  source: commonroad
  root: ../shared/data/commonroad_ngsim
  out: data/ngsim
model:
  size: tiny
loss:
  field_margin: 1.15
  eps_safe: 0.0
train:
  max_steps: 2500
  batch_size: 32
  warmup_steps: 100
  checkpoint_every: 250
  out: outputs/ngsim_camera/sft
rl:
  checkpoint: outputs/ngsim_camera/sft/last.ckpt
  out: outputs/ngsim_camera/rl
eval:
  checkpoint: outputs/ngsim_camera/sft/last.ckpt
  out: outputs/ngsim_camera/evaluate
  stride: 3
export:
  checkpoint: outputs/ngsim_camera/sft/last.ckpt
  out: outputs/ngsim_camera/export
