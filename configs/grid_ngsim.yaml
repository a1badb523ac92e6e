# Recipe: the ablation grid on NGSIM (CommonRoad) with the route-token planner (configs/ngsim_route.yaml's model
# and loss), two seeds per training cell, at a per-cell budget that fits this 2-core CPU (docs/grid.md):
#   python -m stages.grid configs/grid_ngsim.yaml report  (merges this into params.yaml, then builds the grid's
#                                                          report and what it needs)
# Its outputs go under outputs/ngsim_grid/, beside the default pipeline's.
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
  max_steps: 200
  batch_size: 32
  warmup_steps: 20
  checkpoint_every: 100
rl:
  steps: 10
  reward_workers: 1  # an rl cell then reserves 2 CPUs (python -m stages.grid): the whole of this machine
baselines:
  out: outputs/ngsim_grid/baselines
eval:
  out: outputs/ngsim_grid/evaluate
  stride: 12  # every 12th of the 2,892 test samples: 241 scenes per cell
  sweep_samples: 32
export:
  out: outputs/ngsim_grid/export
grid:
  name: ngsim
  seeds: [0, 1]
  out: outputs/ngsim_grid
  report: outputs/ngsim_grid/report
