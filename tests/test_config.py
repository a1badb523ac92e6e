"""The params.yaml schema: overrides merge, bad keys and types fail naming the key, params.yaml matches the schema."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf

from pipeline.config import Config, DEFAULT_PARAMS, flat_params, load_config
from pipeline.errors import ConfigError


def test_override_merges_with_type_conversion():
    cfg = load_config(["train.max_steps=7", "loss.lambda_sap=0.25", "data.source=commonroad"])
    assert cfg.train.max_steps == 7 and isinstance(cfg.train.max_steps, int)
    assert cfg.loss.lambda_sap == 0.25
    assert cfg.data.source == "commonroad"


@pytest.mark.parametrize(
    "override, key",
    [("train.nope=1", "train.nope"), ("train.max_steps=abc", "train.max_steps"), ("nosection.x=1", "nosection")],
)
def test_bad_override_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config([override])


def test_override_without_equals_is_rejected():
    with pytest.raises(ConfigError, match="key=value"):
        load_config(["train.max_steps"])


def test_bad_params_file_names_file_and_key(tmp_path):
    bad = tmp_path / "params.yaml"
    bad.write_text("train:\n  batch_size: many\n")
    with pytest.raises(ConfigError, match=r"params\.yaml.*train\.batch_size"):
        load_config([], path=bad)


def test_params_yaml_lists_exactly_the_schema_keys():
    """params.yaml is what users edit and `dvc exp run -S` changes: it must hold every key and nothing else."""
    schema = flat_params(OmegaConf.to_container(OmegaConf.structured(Config)))
    on_disk = flat_params(OmegaConf.to_container(OmegaConf.load(DEFAULT_PARAMS)))
    assert set(on_disk) == set(schema)


def test_config_is_read_only():
    cfg = load_config([])
    with pytest.raises(Exception):
        cfg.train.max_steps = 3
