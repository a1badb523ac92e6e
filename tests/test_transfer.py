"""Cross-dataset evaluation (pipeline.training.transfer, stages.evaluate): a checkpoint trained on one prepared
folder evaluated on another's test split, both recorded; a folder the model cannot take refused naming the field."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.training.fit import train_sft
from pipeline.training.transfer import trained_on
from tests.factories import render_settings, small_config, source_samples, write_shards


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, Path]:
    """A 2-step SFT run on source "a" (its folder, its checkpoint)."""
    root = tmp_path_factory.mktemp("transfer")
    folder = write_shards(root / "a", source_samples("a", 8), config=render_settings())
    cfg = small_config(f"data.out={folder}", f"train.out={root / 'sft'}", "train.max_steps=2", "train.batch_size=4",
                       "train.num_workers=0", "train.shuffle_buffer=8", "train.accelerator=cpu", "train.devices=1",
                       "train.checkpoint_every=0", "train.warmup_steps=1", "loss.use_field=false")
    return folder, train_sft(cfg, tracking=False).checkpoint


def evaluate(checkpoint: Path, data: Path, out: Path) -> dict:
    from stages.evaluate import main

    main([f"data.out={data}", f"eval.checkpoint={checkpoint}", f"eval.out={out}",
          f"tracking.tracking_uri=sqlite:///{out.parent / 'mlruns.db'}", "eval.best_of=2", "eval.batch_size=2",
          "eval.sweep=none", "eval.figures=0", "eval.bootstrap_resamples=0"])
    return json.loads((out / "metrics.json").read_text())


def test_a_checkpoint_evaluated_on_another_source_records_both(run, tmp_path):
    folder, checkpoint = run
    other = source_samples("b", 0, 2)
    far = dataclasses.replace(other[1], expert=other[1].expert * np.float32([10, 1, 1]))  # 10x ahead: past x = 36 m
    data = write_shards(tmp_path / "b", [*source_samples("b", 4, 0), other[0], far], config=render_settings())
    metrics = evaluate(checkpoint, data, tmp_path / "evaluate")
    trained, evaluated = metrics["data"]["trained_on"], metrics["data"]["evaluated_on"]
    assert [(f["location"], f["share"], f["sources"]) for f in trained] == [(str(folder), 1.0, ["a"])]
    assert (evaluated["location"], evaluated["sources"]) == (str(data), ["b"])
    assert metrics["samples"] == 2 and metrics["experts_off_grid"] == 0.5  # the far expert only
    table = (tmp_path / "evaluate" / "table.md").read_text()
    assert f"Trained on a ({folder}, share 1); evaluated on b ({data}); 50% of the evaluated experts" in table


@pytest.mark.parametrize("render, field, expected", [
    ({"fov_deg": 90.0}, "config.data.render.fov_deg", "expected 70.0, as .* has"),
    ({"height": 32}, "config.data.render.height", "expected 16, the model's image_height"),
    ({"enabled": False}, "config.data.render.enabled", "expected true"),
])
def test_a_folder_the_checkpoint_cannot_take_is_refused_naming_the_field(run, tmp_path, capsys, render, field,
                                                                        expected):
    data = write_shards(tmp_path / "c", source_samples("c", 0, 2), config=render_settings(**render))
    with pytest.raises(SystemExit) as exit_:
        evaluate(run[1], data, tmp_path / "evaluate")
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and f"{data}/manifest.json: field '{field}'" in err
    assert re.search(expected, err)


def test_a_training_folder_no_longer_there_is_recorded_without_sources(run, tmp_path):
    folder, checkpoint = run
    moved = tmp_path / "moved"
    shutil.copytree(folder, moved)
    copy = shutil.copy(checkpoint, tmp_path / "last.ckpt")
    shutil.rmtree(folder)
    try:
        assert [f["sources"] for f in trained_on(str(copy))] == [None]
    finally:
        shutil.copytree(moved, folder)
    assert [f["sources"] for f in trained_on(str(copy))] == [["a"]]


def test_evaluating_on_the_training_folder_records_it_without_the_cross_dataset_line(run, tmp_path):
    folder, checkpoint = run
    metrics = evaluate(checkpoint, folder, tmp_path / "evaluate")
    assert metrics["data"]["evaluated_on"]["content_hash"] == metrics["data"]["trained_on"][0]["content_hash"]
    assert metrics["experts_off_grid"] == 0.0
    assert "Trained on" not in (tmp_path / "evaluate" / "table.md").read_text()


def test_the_table_line_names_an_rl_checkpoint_s_folders_by_stage():
    from pipeline.evaluation.report import cross_dataset, data_line

    data = {"trained_on": [{"location": "data/a", "content_hash": "h1", "share": 1.0, "stage": "sft", "sources": ["a"]},
                           {"location": "data/a", "content_hash": "h1", "share": None, "stage": "rl", "sources": None}],
            "evaluated_on": {"location": "data/b", "content_hash": "h2", "sources": ["b"]}}
    assert cross_dataset(data)
    assert data_line(data, 0.25) == ("\nTrained on a (data/a, share 1); sources unknown (data/a, RL scenes); "
                                     "evaluated on b (data/b); 25% of the evaluated experts leave the checkpoint's "
                                     "token grid.\n")
    data["evaluated_on"]["content_hash"] = "h1"  # the RL folder is the evaluated one: not a cross-dataset evaluation
    assert not cross_dataset(data)
