# Recipe, on top of configs/grid_ngsim.yaml: the AutoEdit ablation on NGSIM (docs/autoedit.md). SFT in the paper's
# form, with L_DLM on the masked positions only, and with the default editor training (also clean-goal SAP, token
# scatter, self-correction pairs); RL tunes the paper's form and the default, each with the composed credit on every
# edit decision and with eq. 17's rewrites-only indicator.
#   python -m stages.grid configs/grid_ngsim.yaml configs/grid_autoedit.yaml report
# Two seeds per cell, and the one-change-at-a-time chain cut to three rows, to fit this 2-core CPU; the whole chain is
# grid.variants=[paper,masked,cleangoal,scatter,selfpairs]. Its outputs go under outputs/autoedit_grid/.
baselines:
  out: outputs/autoedit_grid/baselines
eval:
  out: outputs/autoedit_grid/evaluate
export:
  out: outputs/autoedit_grid/export
grid:
  name: autoedit
  variants: [paper, masked, selfpairs]
  credits: [composed, changed]
  rl_from: [selfpairs, paper]
  seeds: [0, 1]
  out: outputs/autoedit_grid
  report: outputs/autoedit_grid/report
