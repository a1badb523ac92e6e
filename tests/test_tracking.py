"""How runs are grouped and named in MLflow: stages that DVC runs are children of one parent run per pipeline
invocation, each tagged with its cell and factors; the experiment is tagged for the model-development UI; metric
names follow one scheme."""

from __future__ import annotations

from pathlib import Path

import mlflow
import pytest

from pipeline import tracking
from pipeline.config import load_config
from pipeline.tracking import (
    CELL_TAG,
    EXPERIMENT_KIND,
    PARENT_TAG,
    PIPELINE_TAG,
    STAGE_ENV,
    metric_names,
    open_store,
    pipeline_identity,
    start_run,
)


def config(tmp_path: Path, *overrides: str):
    return load_config([f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlruns.db'}", "tracking.experiment=grid",
                        *overrides], path=None)


def runs(cfg) -> dict[str, mlflow.entities.Run]:
    client = mlflow.MlflowClient(cfg.tracking.tracking_uri)
    experiment = client.get_experiment_by_name(cfg.tracking.experiment)
    return {r.info.run_name: r for r in client.search_runs([experiment.experiment_id])}


def test_stages_under_dvc_are_children_of_one_pipeline_run_with_their_cell_and_factors(tmp_path, monkeypatch):
    monkeypatch.setenv(STAGE_ENV, "sft@dlm-0")
    cfg = config(tmp_path, "tracking.tags.variant=dlm", "tracking.tags.seed=0")
    with start_run(cfg, "sft"):
        mlflow.log_metric("train/dlm", 1.0)
    monkeypatch.setenv(STAGE_ENV, "evaluate_sft@dlm-0")
    with start_run(config(tmp_path, "tracking.tags.variant=dlm"), "evaluate"):
        pass
    found = runs(cfg)
    assert set(found) == {"sft@dlm-0", "evaluate_sft@dlm-0", f"pipeline {pipeline_identity()['pipeline.commit'][:8]}"}
    parent = next(r for name, r in found.items() if name.startswith("pipeline "))
    assert parent.data.tags["stage"] == "pipeline" and parent.data.tags["pipeline.command"] == "dvc repro"
    assert parent.data.tags[PIPELINE_TAG] == pipeline_identity()[PIPELINE_TAG]
    for name in ("sft@dlm-0", "evaluate_sft@dlm-0"):
        tags = found[name].data.tags
        assert tags[PARENT_TAG] == parent.info.run_id and tags[CELL_TAG] == name and tags["variant"] == "dlm"
    assert found["sft@dlm-0"].data.tags["seed"] == "0"
    client = mlflow.MlflowClient(cfg.tracking.tracking_uri)
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} == {"params.yaml"}


def test_a_stage_run_by_hand_is_a_run_of_its_own(tmp_path, monkeypatch):
    monkeypatch.delenv(STAGE_ENV, raising=False)
    cfg = config(tmp_path)
    with start_run(cfg, "evaluate"):
        pass
    (run,) = runs(cfg).values()
    assert run.info.run_name == "evaluate" and PARENT_TAG not in run.data.tags and CELL_TAG not in run.data.tags


def test_the_pipeline_identity_follows_the_params_and_only_them(tmp_path, monkeypatch):
    monkeypatch.setattr(tracking, "REPO_ROOT", tmp_path)
    (tmp_path / "params.yaml").write_text("train:\n  max_steps: 10\n")
    first = pipeline_identity()
    assert pipeline_identity() == first
    (tmp_path / "params.yaml").write_text("train:\n  max_steps: 20\n")
    second = pipeline_identity()
    assert second[PIPELINE_TAG] != first[PIPELINE_TAG] and second["pipeline.commit"] == first["pipeline.commit"]
    monkeypatch.setenv("DVC_EXP_NAME", "grid-ngsim")
    assert pipeline_identity()[PIPELINE_TAG] != second[PIPELINE_TAG]


def test_the_experiment_opens_in_the_model_development_ui(tmp_path):
    cfg = config(tmp_path)
    mlflow.MlflowClient(cfg.tracking.tracking_uri).create_experiment("grid")  # made before the tag existed
    open_store(cfg)
    experiment = mlflow.MlflowClient(cfg.tracking.tracking_uri).get_experiment_by_name("grid")
    assert {k: experiment.tags.get(k) for k in EXPERIMENT_KIND} == EXPERIMENT_KIND


def test_metric_names_nest_with_slashes_and_leave_out_what_is_not_a_number():
    summary = {"draft": {"pdms": 59.6, "nc": 92.9}, "samples": 211, "data_hash": "abc", "skipped": True,
               "draft_vs_human": {"mean": -19.6, "low": -31.2}}
    assert metric_names(summary, "test") == {"test/draft/pdms": 59.6, "test/draft/nc": 92.9, "test/samples": 211.0,
                                              "test/draft_vs_human/mean": -19.6, "test/draft_vs_human/low": -31.2}


@pytest.fixture(autouse=True)
def _fresh_store_cache(monkeypatch):
    """open_store remembers the stores this process opened; each test opens its own."""
    monkeypatch.setattr(tracking, "_opened", {})
