stages:
  prepare:
    cmd: python -m stages.prepare
    deps:
      - data_prep
      - pipeline/scene.py
      - pipeline/pdms/observation.py
      - stages/prepare.py
    params:
      - data
    outs:
      - ${data.out}
  baselines:
    cmd: python -m stages.baselines
    deps:
      - ${data.out}
      - pipeline/pdms
      - pipeline/baselines.py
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
