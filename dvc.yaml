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
