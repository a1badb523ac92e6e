"""The settings: frozen dataclass objects from schema <- params.yaml <- recipes <- overrides; bad keys, types and
choices fail at merge time naming the key, bad values fail naming the key, params.yaml matches the schema."""

from __future__ import annotations

import dataclasses
import pickle

import pytest
from omegaconf import OmegaConf

from pipeline.config import (
    DEFAULT_PARAMS,
    Baseline,
    Config,
    DecodeConfig,
    ModelConfig,
    OnError,
    Schedule,
    TrainConfig,
    config_from_dict,
    flat_params,
    load_config,
    to_dict,
)
from pipeline.errors import ConfigError
from pipeline.model.spec import PRESETS


def test_override_merges_with_type_conversion():
    cfg = load_config(["train.max_steps=7", "loss.lambda_sap=0.25", "data.source=commonroad"])
    assert cfg.train.max_steps == 7 and isinstance(cfg.train.max_steps, int)
    assert cfg.loss.lambda_sap == 0.25
    assert cfg.data.source == "commonroad"


def test_the_result_is_plain_frozen_dataclasses_that_pickle():
    cfg = load_config([])
    assert type(cfg) is Config and type(cfg.train) is TrainConfig and type(cfg.model) is ModelConfig
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.train.max_steps = 3  # type: ignore[misc]
    assert pickle.loads(pickle.dumps(cfg)) == cfg


@pytest.mark.parametrize(
    "override, key",
    [("train.nope=1", "train.nope"), ("train.max_steps=abc", "train.max_steps"), ("nosection.x=1", "nosection")],
)
def test_bad_override_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config([override])


@pytest.mark.parametrize("override, key, choices", [
    ("data.on_error=ignore", "data.on_error", "skip, raise"),
    ("decode.schedule=fast", "decode.schedule", "draft_edit, asd"),
    ("rl.baseline=mean", "rl.baseline", "goal, group"),
    ("eval.sweep=some", "eval.sweep", "none, draft_edit, goals, all"),
    ("model.size=huge", "model.size", "tiny, paper, custom"),
])
def test_a_choice_outside_its_enum_fails_at_merge_naming_the_key_and_the_choices(override, key, choices):
    expected = rf"override '{override}': bad setting '{key}'.*expected one of \[{choices}\]"
    with pytest.raises(ConfigError, match=expected):
        load_config([override])


def test_choices_are_enums_that_compare_and_format_as_their_names():
    cfg = load_config(["data.on_error=raise", "decode.schedule=asd", "rl.baseline=group"])
    assert cfg.data.on_error is OnError["raise"] and cfg.decode.schedule is Schedule.asd
    assert cfg.rl.baseline == "group" and f"{cfg.rl.baseline}" == "group" and cfg.rl.baseline is Baseline.group
    assert to_dict(cfg)["decode"]["schedule"] == "asd"  # plain strings for JSON, checkpoints and MLflow
    assert DecodeConfig(schedule="asd").schedule is Schedule.asd  # built in code from the name
    with pytest.raises(ConfigError, match=r"decode.schedule: expected one of \['draft_edit', 'asd'\], got 'x'"):
        DecodeConfig(schedule="x")


@pytest.mark.parametrize("override, message", [
    ("train.lr=-1", "train.lr: expected a positive value, got -1.0"),
    ("decode.s_draft=15", r"decode.s_draft: expected 1 ... 14 drafting steps, got 15"),
    ("decode.edit_threshold=1.5", r"decode.edit_threshold: expected a probability in \[0, 1\], got 1.5"),
    ("loss.beta_min=2", "loss.beta_min/beta_max: expected 0 < beta_min <= beta_max"),
    ("data.render.fov_deg=200", r"data.render.fov_deg: expected a field of view in \(0, 180\) degrees"),
    ("rl.inner_steps=0", "rl.inner_steps: expected >= 1, got 0"),
    ("model.d_model=102", r"model.d_model: expected a multiple of model.n_heads \(4\), got 102"),
    ("tokens.resolution=0.3", "tokens.x_min/x_max: expected a range that is a whole number of bins of 0.3 m"),
])
def test_a_value_out_of_range_fails_naming_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config([override])


def test_rules_across_sections_are_checked_once_the_sections_are_built():
    with pytest.raises(ConfigError, match=r"eval.batch_size: expected <= pdms.scene_cache_size \(64\), got 65"):
        load_config(["eval.batch_size=65"])
    assert load_config(["eval.batch_size=65", "pdms.processes=2"]).eval.batch_size == 65
    with pytest.raises(ConfigError, match=r"rl.n_goals: expected <= decode.top_k \(4\) goals, got 5"):
        load_config(["decode.top_k=4", "eval.best_of=4", "export.n_goals=4", "rl.n_goals=5"])
    with pytest.raises(ConfigError, match="decode.top_k: expected <= the 64 goal cells of the token grid"):
        load_config(["tokens.x_min=0", "tokens.x_max=8", "tokens.y_min=0", "tokens.y_max=8", "tokens.resolution=1"])
    with pytest.raises(ConfigError, match="eval.batch_size"):  # dataclasses.replace checks them again
        dataclasses.replace(load_config([]), eval=dataclasses.replace(load_config([]).eval, batch_size=99))


def test_model_settings_override_the_preset_field_by_field():
    tiny = PRESETS["tiny"]
    assert load_config([]).model.spec() == tiny
    spec = load_config(["model.d_model=256", "model.route_points=16"]).model.spec()
    assert spec == dataclasses.replace(tiny, d_model=256, route_points=16)
    assert load_config(["model.size=paper"]).model.spec() == PRESETS["paper"]
    with pytest.raises(ConfigError, match="model.size=custom: expected every model field set, got none for d_model"):
        load_config(["model.size=custom"])
    every = [f"model.{k}={v}" for k, v in to_dict(tiny).items()]
    assert load_config(["model.size=custom", *every]).model.spec() == tiny


def test_recipes_layer_over_params_and_under_overrides(tmp_path):
    first, second = tmp_path / "a.yaml", tmp_path / "b.yml"
    first.write_text("train:\n  max_steps: 5\n  batch_size: 4\nmodel:\n  route_points: 16\n")
    second.write_text("train:\n  batch_size: 8\n")
    cfg = load_config([str(first), str(second), "train.max_steps=9"])
    assert (cfg.train.max_steps, cfg.train.batch_size, cfg.model.spec().route_points) == (9, 8, 16)
    assert cfg.train.lr == load_config([]).train.lr  # params.yaml's value where no recipe sets it
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  max_step: 5\n")
    with pytest.raises(ConfigError, match=rf"recipe {bad}: bad setting 'train.max_step'"):
        load_config([str(bad)])
    with pytest.raises(ConfigError, match="no such file"):
        load_config([str(tmp_path / "missing.yaml")])


def test_the_shipped_recipes_load():
    for recipe in sorted((DEFAULT_PARAMS.parent / "configs").glob("*.yaml")):
        load_config([str(recipe)])


def test_an_argument_that_is_neither_an_override_nor_a_recipe_is_rejected():
    with pytest.raises(ConfigError, match="key=value or a recipe file"):
        load_config(["train.max_steps"])


def test_bad_params_file_names_file_and_key(tmp_path):
    bad = tmp_path / "params.yaml"
    bad.write_text("train:\n  batch_size: many\n")
    with pytest.raises(ConfigError, match=r"params\.yaml.*train\.batch_size"):
        load_config([], path=bad)


def test_params_yaml_is_the_schema_defaults():
    """params.yaml is what users edit and `dvc exp run -S` changes: it must hold every key and nothing else, with
    the schema's defaults (`make params` writes it)."""
    schema = flat_params(to_dict(Config()))
    on_disk = flat_params(OmegaConf.to_container(OmegaConf.load(DEFAULT_PARAMS)))
    assert on_disk == schema


def test_a_checkpoint_config_round_trips_and_old_preset_zeros_still_load():
    cfg = load_config(["model.route_points=16", "rl.baseline=group"])
    assert config_from_dict(to_dict(cfg)) == cfg
    old = to_dict(load_config([]))
    old["model"].update(d_model=0, n_layers=0, camera_pool=0, dropout=0.0, route_points=0)  # "0 = the preset's"
    assert config_from_dict(old, "old.ckpt").model.spec() == PRESETS["tiny"]
    with pytest.raises(ConfigError, match="old.ckpt: .*train.nope"):
        config_from_dict({**old, "train": {"nope": 1}}, "old.ckpt")
