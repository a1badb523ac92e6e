# Set-up and entry points. `make repro` and `make test` create the environment when it is missing.
VENV ?= .venv
PY := $(VENV)/bin/python
FIND_LINKS := $(if $(wildcard /opt/wheels),--find-links /opt/wheels,)
export DVC_NO_ANALYTICS := 1
export MLFLOW_DISABLE_TELEMETRY := true
export RAY_USAGE_STATS_ENABLED := 0
export SDL_VIDEODRIVER := dummy
export SDL_AUDIODRIVER := dummy
export MPLCONFIGDIR := $(CURDIR)/.cache/matplotlib

.PHONY: env repro results check test test-slow bench clean-env params

env: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet uv==0.13.14
	$(VENV)/bin/uv pip install --python $(PY) --compile-bytecode $(FIND_LINKS) -e '.[dev]'
	touch $@

repro: env
	PATH="$(CURDIR)/$(VENV)/bin:$$PATH" $(VENV)/bin/dvc repro

# The README's headline table, from the outputs of `make repro`.
results: env
	$(PY) -m stages.results

# What CI runs (.ci/run): the linter, the layering and DVC-deps checks, then the tests.
check: env
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q tests/test_layers.py
	$(PY) -m pytest -q --ignore=tests/test_layers.py

test: env
	$(PY) -m pytest -q

test-slow: env
	$(PY) -m pytest -q -m slow

bench: env
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean-env:
	rm -rf $(VENV)

# Rewrite params.yaml from the schema's defaults (after adding a setting to pipeline/config.py).
params: env
	$(PY) -c "from omegaconf import OmegaConf; from pipeline.config import Config; print(OmegaConf.to_yaml(OmegaConf.structured(Config)), end='')" > params.yaml
