# The SFT loss terms in one plot (the sft stage's own plot entry shows the total): pipeline.losses.LOSS_TERMS and
# the total (tests/test_layers.py holds them equal); runs with a term switched off lack its column, and this plot
# reports it missing.
plots:
  - sft_loss_terms:
      x: step
      y:
        ${train.out}/loss_curve.csv: [dlm, field, sap, route_aux, total]
# Each stage's deps cover every file its command imports (tests/test_layers.py walks the imports and holds it),
# so `dvc repro` never reuses a result of other code.
stages:
  # The fingerprint of data.root's files (stages/inputs.py): it runs on every repro, and prepare, which depends on
  # its output, reruns only when the input files change (data.root is '' for highway-env, so it cannot be a dep).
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
  evaluate:
    cmd: python -m stages.evaluate
    deps:
      - ${eval.checkpoint}
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/shards.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/tracking.py
      - pipeline/devices.py
      - pipeline/tokens.py
      - pipeline/decode
      - pipeline/evaluation
      - pipeline/model
      - pipeline/pdms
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
    cmd: python -m stages.export
    deps:
      - ${export.checkpoint}
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/shards.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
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
      - ${export.out}/actions.onnx
    metrics:
      - ${export.out}/parity.json:
          cache: false
  rl:
    cmd: python -m stages.rl
    deps:
      - ${rl.checkpoint}
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/shards.py
      - data_prep/stream.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/tracking.py
      - pipeline/devices.py
      - pipeline/tokens.py
      - pipeline/decode
      - pipeline/evaluation
      - pipeline/model
      - pipeline/pdms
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
      - ${rl.out}/last.ckpt
    metrics:
      - ${rl.out}/metrics.json:
          cache: false
    plots:
      - ${rl.out}/steps.csv:
          cache: false
          x: step
          y: reward_mean
  sft:
    cmd: python -m stages.sft
    deps:
      - ${data.out}
      - data_prep/__init__.py
      - data_prep/shards.py
      - data_prep/stream.py
      - pipeline/__init__.py
      - pipeline/config.py
      - pipeline/errors.py
      - pipeline/io.py
      - pipeline/scene.py
      - pipeline/tracking.py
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
      - ${train.out}/last.ckpt
      - ${train.out}/checkpoints
    metrics:
      - ${train.out}/metrics.json:
          cache: false
    plots:
      - ${train.out}/loss_curve.csv:
          cache: false
          x: step
          y: total
