# The SFT loss terms in one plot (each sft cell's own plot entry shows the total): pipeline.losses.LOSS_TERMS and
# the total (tests/test_layers.py holds them equal); runs with a term switched off lack its column, and this plot
# reports it missing. The curve shown is the first cell RL starts from, first seed.
plots:
  - sft_loss_terms:
      x: step
      y:
        ${grid.out}/sft/${grid.rl_from.0}-s${grid.seeds.0}/loss_curve.csv: [dlm, field, sap, self, route_aux, total]
  - grid_draft_edit_sweep:
      x: k_edit
      y:
        ${grid.report}/sweeps/draft_edit.csv: pdms
  - grid_goals_sweep:
      x: n_goals
      y:
        ${grid.report}/sweeps/goals.csv: pdms
# Each stage's deps cover every file its command imports (tests/test_layers.py walks the imports and holds it),
# so `dvc repro` never reuses a result of other code.
#
# The ablation grid (docs/grid.md): the sft, rl and evaluate_* stages are matrices over params.yaml's grid
# section; a cell is `sft@<variant>-<seed>`, `rl@<variant>-<credit>-<seed>`, `evaluate_sft@<variant>-<seed>`, ...
# and its folder is the one pipeline.evaluation.grid names (tests/test_grid.py holds them equal). `evaluate` and
# `export` take the final checkpoint (RL of the first grid.rl_from variant, the first credit form and seed);
# `report` aggregates.
stages:
  inputs:
    cmd: python -m stages.inputs
    always_changed: true
    deps:
      - data_prep/__init__.py
      - data_prep/inputs.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/model/__init__.py
      - pipeline/model/spec.py
      - stages/__init__.py
      - stages/common.py
      - stages/inputs.py
    params:
      - data.root
      - data.navsim_maps_root
    outs:
      - data/inputs.json:
          cache: false
  prepare:
    cmd: python -m stages.prepare
    deps:
      - data/inputs.json
      - data_prep
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/provenance.py
      - pipeline/tracking.py
      - pipeline/model/__init__.py
      - pipeline/model/spec.py
      - pipeline/pdms
      - stages/__init__.py
      - stages/common.py
      - stages/prepare.py
    params:
      - data
    outs:
      - ${data.out}
  baselines:
    cmd: python -m stages.baselines
    deps:
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/shards.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/provenance.py
      - pipeline/tracking.py
      - pipeline/evaluation/__init__.py
      - pipeline/evaluation/baselines.py
      - pipeline/model/__init__.py
      - pipeline/model/spec.py
      - pipeline/pdms
      - stages/__init__.py
      - stages/common.py
      - stages/baselines.py
    params:
      - pdms
      - baselines
    metrics:
      - ${baselines.out}/metrics.json:
          cache: false
    outs:
      - ${baselines.out}/table.md:
          cache: false
  sft:
    matrix:
      variant: ${grid.variants}
      seed: ${grid.seeds}
    cmd: >-
      python -m stages.sft configs/grid/${item.variant}.yaml train.seed=${item.seed}
      train.out=${grid.out}/sft/${item.variant}-s${item.seed}
      tracking.tags.variant=${item.variant} tracking.tags.seed=${item.seed}
    deps:
      - ${data.out}
      - configs/grid/${item.variant}.yaml
      - data_prep/__init__.py
      - data_prep/compat.py
      - data_prep/mix.py
      - data_prep/shards.py
      - data_prep/stream.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/provenance.py
      - pipeline/tracking.py
      - pipeline/ray_runtime.py
      - pipeline/losses.py
      - pipeline/targets.py
      - pipeline/tokens.py
      - pipeline/model
      - pipeline/training
      - stages/__init__.py
      - stages/common.py
      - stages/sft.py
    params:
      - model
      - tokens
      - loss
      - train
    outs:
      - ${grid.out}/sft/${item.variant}-s${item.seed}/last.ckpt
      - ${grid.out}/sft/${item.variant}-s${item.seed}/checkpoints
    metrics:
      - ${grid.out}/sft/${item.variant}-s${item.seed}/metrics.json:
          cache: false
    plots:
      - ${grid.out}/sft/${item.variant}-s${item.seed}/loss_curve.csv:
          cache: false
          x: step
          y: total
  rl:
    matrix:
      variant: ${grid.rl_from}
      credit: ${grid.credits}
      seed: ${grid.seeds}
    cmd: >-
      python -m stages.rl configs/grid/credit_${item.credit}.yaml rl.seed=${item.seed}
      rl.checkpoint=${grid.out}/sft/${item.variant}-s${item.seed}/last.ckpt
      rl.out=${grid.out}/rl/${item.variant}-${item.credit}-s${item.seed}
      tracking.tags.variant=${item.variant} tracking.tags.credit=${item.credit} tracking.tags.seed=${item.seed}
    deps:
      - ${grid.out}/sft/${item.variant}-s${item.seed}/last.ckpt
      - ${data.out}
      - configs/grid/credit_${item.credit}.yaml
      - data_prep/__init__.py
      - data_prep/shards.py
      - data_prep/stream.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/provenance.py
      - pipeline/tracking.py
      - pipeline/devices.py
      - pipeline/tokens.py
      - pipeline/decode
      - pipeline/evaluation
      - pipeline/model
      - pipeline/pdms
      - pipeline/ray_runtime.py
      - pipeline/rl
      - pipeline/training/__init__.py
      - pipeline/training/checkpoint.py
      - stages/__init__.py
      - stages/common.py
      - stages/rl.py
    params:
      - rl
      - decode
      - pdms
      - eval.best_of
      - eval.batch_size
    outs:
      - ${grid.out}/rl/${item.variant}-${item.credit}-s${item.seed}/last.ckpt
    metrics:
      - ${grid.out}/rl/${item.variant}-${item.credit}-s${item.seed}/metrics.json:
          cache: false
    plots:
      - ${grid.out}/rl/${item.variant}-${item.credit}-s${item.seed}/steps.csv:
          cache: false
          x: step
          y: reward_mean
  evaluate_sft:
    matrix:
      variant: ${grid.variants}
      seed: ${grid.seeds}
    cmd: >-
      python -m stages.evaluate eval.checkpoint=${grid.out}/sft/${item.variant}-s${item.seed}/last.ckpt eval.out=${grid.out}/evaluate/sft-${item.variant}-s${item.seed}
      eval.label=SFT-${item.variant} eval.sweep=none eval.figures=0
      tracking.tags.variant=${item.variant} tracking.tags.seed=${item.seed}
    deps:
      - ${grid.out}/sft/${item.variant}-s${item.seed}/last.ckpt
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/compat.py
      - data_prep/shards.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/provenance.py
      - pipeline/tracking.py
      - pipeline/devices.py
      - pipeline/tokens.py
      - pipeline/decode
      - pipeline/evaluation
      - pipeline/model
      - pipeline/pdms
      - pipeline/training/__init__.py
      - pipeline/training/checkpoint.py
      - pipeline/training/transfer.py
      - stages/__init__.py
      - stages/common.py
      - stages/evaluate.py
    params:
      - decode
      - eval
      - pdms
    metrics:
      - ${grid.out}/evaluate/sft-${item.variant}-s${item.seed}/metrics.json:
          cache: false
    outs:
      - ${grid.out}/evaluate/sft-${item.variant}-s${item.seed}/table.md:
          cache: false
      - ${grid.out}/evaluate/sft-${item.variant}-s${item.seed}/scenes.csv:
          cache: false
  evaluate_rl:
    matrix:
      variant: ${grid.rl_from}
      credit: ${grid.credits}
      seed: ${grid.seeds}
    cmd: >-
      python -m stages.evaluate eval.checkpoint=${grid.out}/rl/${item.variant}-${item.credit}-s${item.seed}/last.ckpt
      eval.out=${grid.out}/evaluate/rl-${item.variant}-${item.credit}-s${item.seed}
      eval.label=RL-${item.variant}-${item.credit} eval.sweep=none eval.figures=0
      tracking.tags.variant=${item.variant} tracking.tags.credit=${item.credit} tracking.tags.seed=${item.seed}
    deps:
      - ${grid.out}/rl/${item.variant}-${item.credit}-s${item.seed}/last.ckpt
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/compat.py
      - data_prep/shards.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/provenance.py
      - pipeline/tracking.py
      - pipeline/devices.py
      - pipeline/tokens.py
      - pipeline/decode
      - pipeline/evaluation
      - pipeline/model
      - pipeline/pdms
      - pipeline/training/__init__.py
      - pipeline/training/checkpoint.py
      - pipeline/training/transfer.py
      - stages/__init__.py
      - stages/common.py
      - stages/evaluate.py
    params:
      - decode
      - eval
      - pdms
    metrics:
      - ${grid.out}/evaluate/rl-${item.variant}-${item.credit}-s${item.seed}/metrics.json:
          cache: false
    outs:
      - ${grid.out}/evaluate/rl-${item.variant}-${item.credit}-s${item.seed}/table.md:
          cache: false
      - ${grid.out}/evaluate/rl-${item.variant}-${item.credit}-s${item.seed}/scenes.csv:
          cache: false
  evaluate:
    cmd: python -m stages.evaluate eval.checkpoint=${grid.out}/rl/${grid.rl_from.0}-${grid.credits.0}-s${grid.seeds.0}/last.ckpt eval.label=RL
    deps:
      - ${grid.out}/rl/${grid.rl_from.0}-${grid.credits.0}-s${grid.seeds.0}/last.ckpt
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/compat.py
      - data_prep/shards.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/provenance.py
      - pipeline/tracking.py
      - pipeline/devices.py
      - pipeline/tokens.py
      - pipeline/decode
      - pipeline/evaluation
      - pipeline/model
      - pipeline/pdms
      - pipeline/training/__init__.py
      - pipeline/training/checkpoint.py
      - pipeline/training/transfer.py
      - stages/__init__.py
      - stages/common.py
      - stages/evaluate.py
    params:
      - decode
      - eval
      - pdms
    metrics:
      - ${eval.out}/metrics.json:
          cache: false
    outs:
      - ${eval.out}/table.md:
          cache: false
      - ${eval.out}/scenes.csv:
          cache: false
    plots:
      - ${eval.out}/figures:
          cache: false
      - ${eval.out}/sweeps/draft_edit.csv:
          cache: false
          x: k_edit
          y: pdms
      - ${eval.out}/sweeps/draft_edit.png:
          cache: false
      - ${eval.out}/sweeps/goals.csv:
          cache: false
          x: n_goals
          y: pdms
      - ${eval.out}/sweeps/goals.png:
          cache: false
  export:
    cmd: python -m stages.export export.checkpoint=${grid.out}/rl/${grid.rl_from.0}-${grid.credits.0}-s${grid.seeds.0}/last.ckpt
    deps:
      - ${grid.out}/rl/${grid.rl_from.0}-${grid.credits.0}-s${grid.seeds.0}/last.ckpt
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/shards.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/provenance.py
      - pipeline/tracking.py
      - pipeline/tokens.py
      - pipeline/decode
      - pipeline/deploy
      - pipeline/model
      - stages/__init__.py
      - stages/common.py
      - stages/export.py
    params:
      - export
      - decode
    outs:
      - ${export.out}/prompt.onnx
      - ${export.out}/prefill.onnx
      - ${export.out}/actions.onnx
    metrics:
      - ${export.out}/parity.json:
          cache: false
      - ${export.out}/latency.json:
          cache: false
  closed_loop:
    cmd: python -m stages.closed_loop "closed_loop.checkpoints=[${grid.out}/sft/${grid.rl_from.0}-s${grid.seeds.0}/last.ckpt,${grid.out}/rl/${grid.rl_from.0}-${grid.credits.0}-s${grid.seeds.0}/last.ckpt]"
    deps:
      - ${grid.out}/sft/${grid.rl_from.0}-s${grid.seeds.0}/last.ckpt
      - ${grid.out}/rl/${grid.rl_from.0}-${grid.credits.0}-s${grid.seeds.0}/last.ckpt
      - ${data.out}
      - data_prep
      - pipeline
      - stages/__init__.py
      - stages/common.py
      - stages/closed_loop.py
    params:
      - closed_loop
      - data.highway_env
      - data.render
      - decode
      - pdms
      - eval
    metrics:
      - ${closed_loop.out}/metrics.json:
          cache: false
    outs:
      - ${closed_loop.out}/table.md:
          cache: false
      - ${closed_loop.out}/episodes.csv:
          cache: false
    plots:
      - ${closed_loop.out}/figures:
          cache: false
  report:
    cmd: python -m stages.report
    deps:
      - ${grid.out}/evaluate
      - ${eval.out}/sweeps/draft_edit.csv
      - ${eval.out}/sweeps/goals.csv
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/shards.py
      - pipeline
      - stages/__init__.py
      - stages/common.py
      - stages/report.py
    params:
      - grid
      - eval.bootstrap_resamples
      - eval.seed
    metrics:
      - ${grid.report}/metrics.json:
          cache: false
    outs:
      - ${grid.report}/report.md:
          cache: false
      - ${grid.report}/table3_components.md:
          cache: false
      - ${grid.report}/table3_components.csv:
          cache: false
      - ${grid.report}/table1_autoedit.md:
          cache: false
      - ${grid.report}/table1_autoedit.csv:
          cache: false
      - ${grid.report}/credit_ablation.md:
          cache: false
      - ${grid.report}/credit_ablation.csv:
          cache: false
      - ${grid.report}/sweeps:
          cache: false
      - ${grid.report}/figures:
          cache: false
