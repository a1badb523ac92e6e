# Recipe, on top of configs/grid_ngsim.yaml: the AutoEdit ablation on NGSIM (docs/autoedit.md). Each SFT variant adds
# one change to how the editor is trained, from the paper's form to the default; RL tunes the paper's form and the
# default, each with the composed credit on every edit decision and with eq. 17's changes-only indicator.
#   python -m stages.grid configs/grid_ngsim.yaml configs/grid_autoedit.yaml report
# One seed per cell (the per-cell budget of the NGSIM grid); its outputs go under outputs/autoedit_grid/.
baselines:
  out: outputs/autoedit_grid/baselines
eval:
  out: outputs/autoedit_grid/evaluate
export:
  out: outputs/autoedit_grid/export
grid:
  name: autoedit
  variants: [paper, masked, cleangoal, scatter, selfpairs]
  credits: [composed, changed]
  rl_from: [selfpairs, paper]
  seeds: [0]
  out: outputs/autoedit_grid
  report: outputs/autoedit_grid/report
