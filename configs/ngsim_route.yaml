# Recipe: the route-token planner on NGSIM: configs/ngsim_camera.yaml plus 16 route points in the prompt
# (model.route_points; docs/model.md).
#   python -m stages.prepare configs/ngsim_route.yaml data.root=/path/to/commonroad_ngsim
#   python -m stages.sft configs/ngsim_route.yaml          (then stages.evaluate, stages.rl, stages.export alike)
# Layered over params.yaml; key=value overrides after it win (train.max_steps=6000 train.resume=last).
data:
  source: commonroad
  root: ../shared/data/commonroad_ngsim
  out: data/ngsim
model:
  size: tiny
  route_points: 16
loss:
  field_margin: 1.15
  eps_safe: 0.0
train:
  max_steps: 2500
  batch_size: 32
  warmup_steps: 100
  checkpoint_every: 250
  out: outputs/ngsim_route/sft
rl:
  checkpoint: outputs/ngsim_route/sft/last.ckpt
  out: outputs/ngsim_route/rl
eval:
  checkpoint: outputs/ngsim_route/sft/last.ckpt
  out: outputs/ngsim_route/evaluate
  stride: 3
export:
  checkpoint: outputs/ngsim_route/sft/last.ckpt
  out: outputs/ngsim_route/export
