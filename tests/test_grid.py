"""The ablation grid: its cells' folders agree with dvc.yaml, the settings are checked, and the report's tables
hold hand-computed means, seed spreads, paired differences and intervals of hand-made cell evaluations."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import GridConfig, load_config
from pipeline.errors import ConfigError
from pipeline.evaluation.baselines import METRICS
from pipeline.evaluation.grid import (
    RL,
    SFT,
    build_tables,
    checkpoint_dir,
    evaluation_dir,
    final_checkpoint,
    read_row,
    rl_level,
    table_rows,
)
from pipeline.evaluation.grid_report import SWEEP_FILES
from tests.factories import driving_sample, write_shards

REPO = Path(__file__).resolve().parent.parent
METHODS = ("human", "constant_velocity", "pdm_closed", "draft", "autoedit", "best_of_6")
KEYS, GROUPS = ["a0", "a1", "b0", "b1"], ["log|a", "log|a", "log|b", "log|b"]


def write_cell(path: Path, draft, autoedit, edited, keys=KEYS, groups=GROUPS, copies=None):
    """scenes.csv of one cell: every metric of the draft row is `draft[i]`, of the AutoEdit row `autoedit[i]`;
    copy rates `copies` (0.25 per scene when not given)."""
    path.mkdir(parents=True, exist_ok=True)
    copies = [0.25] * len(keys) if copies is None else copies
    with open(path / "scenes.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["key", "group", "frame", *(f"{m}.{x}" for m in METHODS for x in METRICS), "goals_valid",
                         "autoedit_tokens", "copy_visible"])
        for i, (key, group) in enumerate(zip(keys, groups)):
            values = {"draft": draft[i], "autoedit": autoedit[i]}
            writer.writerow([key, group, "full", *(values.get(m, 0.5) for m in METHODS for _ in METRICS), 6,
                             edited[i], copies[i]])


GRID = GridConfig(variants=["dlm", "sap"], credits=["composed", "draft"], seeds=[0, 1], rl_from=["sap"],
                  out="grid", report="report")


def hand_made_grid(root: Path) -> GridConfig:
    """Per row (seed 0, seed 1) draft scores; AutoEdit adds `gain` everywhere; seed 1 is seed 0 + 0.1."""
    grid = GridConfig(**{**GRID.__dict__, "out": str(root / "grid"), "report": str(root / "report")})
    base = {(SFT, "dlm"): [0.2, 0.4, 0.4, 0.6], (SFT, "sap"): [0.3, 0.5, 0.5, 0.7],
            (RL, "sap-composed"): [0.4, 0.6, 0.6, 0.8], (RL, "sap-draft"): [0.35, 0.55, 0.55, 0.75]}
    gain = {(SFT, "dlm"): 0.0, (SFT, "sap"): 0.0, (RL, "sap-composed"): 0.05, (RL, "sap-draft"): 0.01}
    for (kind, level), draft in base.items():
        for seed in grid.seeds:
            d = np.asarray(draft) + 0.1 * seed
            order = [3, 1, 0, 2] if seed else [0, 1, 2, 3]  # one seed lists its scenes in another order
            write_cell(evaluation_dir(grid, kind, level, seed), d[order], (d + gain[kind, level])[order],
                       [[0, 2, 0, 1][i] for i in order], [KEYS[i] for i in order], [GROUPS[i] for i in order])
    return grid


def test_the_tables_hold_hand_computed_means_spreads_and_paired_differences(tmp_path):
    grid = hand_made_grid(tmp_path)
    rows = table_rows(grid)
    assert [r.key for r in rows] == ["sft-dlm", "sft-sap", "rl-sap-composed", "rl-sap-draft"]
    scores = {r.key: read_row(r) for r in rows}
    table3, table1, credit = build_tables(grid, scores, resamples=200)

    by = {r["key"]: r for r in table3.rows}
    assert list(by) == ["sft-dlm", "sft-sap", "rl-sap-composed"]  # DLM -> + SAP -> + RL
    assert by["sft-dlm"]["pdms"] == pytest.approx(45.0)  # seeds 0.4 and 0.5 on average
    assert by["sft-dlm"]["pdms_seed_sd"] == pytest.approx(np.std([40.0, 50.0], ddof=1), abs=1e-4)
    assert by["sft-dlm"]["delta_vs_above_mean"] is None
    for key in ("sft-sap", "rl-sap-composed"):  # each row is the one above + 0.1 on every scene: a point interval
        assert [by[key][f"delta_vs_above_{k}"] for k in ("mean", "low", "high")] == pytest.approx([10.0] * 3)
    assert "+10.0 [+10.0, +10.0]" in table3.markdown and "| DLM |" in table3.markdown

    gains = {r["key"]: r for r in table1.rows}
    assert gains["sft-sap"]["autoedit_gain_mean"] == pytest.approx(0.0)
    assert gains["rl-sap-composed"]["autoedit_gain_mean"] == pytest.approx(5.0)
    assert gains["rl-sap-composed"]["autoedit_tokens_mean"] == pytest.approx(0.75)  # (0 + 2 + 0 + 1) / 4
    assert gains["rl-sap-composed"]["scenes_edited"] == pytest.approx(0.5)
    # AutoEdit raised every scene after RL and left every one as it was after SFT
    assert [gains["rl-sap-composed"][f"scenes_{k}"] for k in ("better", "worse", "unchanged")] == [1.0, 0.0, 0.0]
    assert [gains["sft-sap"][f"scenes_{k}"] for k in ("better", "worse", "unchanged")] == [0.0, 0.0, 1.0]
    assert gains["sft-dlm"]["copy_rate_visible"] == pytest.approx(0.25) and "| 25% |" in table1.markdown

    ablation = {r["key"]: r for r in credit.rows}
    assert ablation["rl-sap-composed"]["draft_delta_vs_reference_mean"] is None
    assert ablation["rl-sap-draft"]["draft_delta_vs_reference_mean"] == pytest.approx(-5.0)
    assert ablation["rl-sap-draft"]["autoedit_delta_vs_reference_mean"] == pytest.approx(-9.0)
    assert ablation["rl-sap-draft"]["autoedit_gain_mean"] == pytest.approx(1.0)


def test_rl_of_several_variants_gets_a_table1_row_each_and_credits_against_its_own_reference(tmp_path):
    grid = GridConfig(**{**GRID.__dict__, "rl_from": ["sap", "dlm"], "seeds": [0], "out": str(tmp_path / "grid")})
    draft = {(SFT, "dlm"): 0.2, (SFT, "sap"): 0.3, (RL, "sap-composed"): 0.5, (RL, "sap-draft"): 0.4,
             (RL, "dlm-composed"): 0.3, (RL, "dlm-draft"): 0.25}
    for (kind, level), d in draft.items():
        write_cell(evaluation_dir(grid, kind, level, 0), [d] * 4, [d + 0.02] * 4, [1] * 4,
                   copies=[0.5, 0.5, 1.0, 1.0])
    rows = table_rows(grid)
    assert [r.key for r in rows] == ["sft-dlm", "sft-sap", "rl-sap-composed", "rl-sap-draft", "rl-dlm-composed",
                                     "rl-dlm-draft"]
    assert rows[4].label == "DLM + RL (composed credit)"
    table3, table1, credit = build_tables(grid, {r.key: read_row(r) for r in rows}, resamples=50)
    assert [r["key"] for r in table3.rows] == ["sft-dlm", "sft-sap", "rl-sap-composed"]
    assert [r["key"] for r in table1.rows] == ["sft-dlm", "sft-sap", "rl-sap-composed", "rl-dlm-composed"]
    assert table1.rows[0]["copy_rate_visible"] == pytest.approx(0.75)
    deltas = {r["key"]: r["draft_delta_vs_reference_mean"] for r in credit.rows}
    assert deltas == {"rl-sap-composed": None, "rl-sap-draft": pytest.approx(-10.0), "rl-dlm-composed": None,
                      "rl-dlm-draft": pytest.approx(-5.0)}


def test_an_uneven_gain_gets_an_interval_that_covers_its_clusters(tmp_path):
    grid = hand_made_grid(tmp_path)
    seed0 = evaluation_dir(grid, SFT, "sap", 0)  # + SAP gains 0.3 on log a's scenes, nothing on log b's
    write_cell(seed0, [0.5, 0.7, 0.4, 0.6], [0.5, 0.7, 0.4, 0.6], [0] * 4)
    write_cell(evaluation_dir(grid, SFT, "sap", 1), [0.6, 0.8, 0.5, 0.7], [0.6, 0.8, 0.5, 0.7], [0] * 4)
    scores = {r.key: read_row(r) for r in table_rows(grid)}
    (table3, *_) = build_tables(grid, scores, resamples=500)
    sap = table3.rows[1]
    assert sap["delta_vs_above_mean"] == pytest.approx(15.0)
    assert sap["delta_vs_above_low"] == pytest.approx(0.0) and sap["delta_vs_above_high"] == pytest.approx(30.0)


def test_cells_of_one_grid_must_have_evaluated_the_same_scenes(tmp_path):
    grid = hand_made_grid(tmp_path)
    write_cell(evaluation_dir(grid, SFT, "sap", 1), [0.5] * 3, [0.5] * 3, [0] * 3, KEYS[:3], GROUPS[:3])
    with pytest.raises(ValueError, match="expected the same test scenes"):
        read_row(table_rows(grid)[1])
    write_cell(evaluation_dir(grid, SFT, "sap", 1), [0.5] * 4, [0.5] * 4, [0] * 4)
    (evaluation_dir(grid, RL, "sap-draft", 0) / "scenes.csv").unlink()
    with pytest.raises(FileNotFoundError, match="rl-sap-draft-s0"):
        [read_row(r) for r in table_rows(grid)]


def test_the_grid_settings_name_what_is_wrong():
    with pytest.raises(ConfigError, match="grid.variants.*no nope.yaml"):
        load_config(["grid.variants=[dlm,nope]"])
    with pytest.raises(ConfigError, match="grid.rl_from"):
        load_config(["grid.variants=[dlm,dacf]"])
    with pytest.raises(ConfigError, match="grid.rl_from"):
        load_config(["grid.rl_from=[sap,sap]"])
    with pytest.raises(ConfigError, match="grid.seeds"):
        load_config(["grid.seeds=[0,0]"])
    with pytest.raises(ConfigError, match="grid.credits.*credit_all.yaml"):
        load_config(["grid.credits=[all]"])


def test_every_variant_and_credit_recipe_is_a_loadable_recipe():
    for recipe in sorted((REPO / "configs" / "grid").glob("*.yaml")):
        load_config([str(recipe)])


def test_dvc_yaml_puts_every_cell_where_the_report_reads_it():
    from dvc.repo import Repo

    cfg = load_config()
    with Repo(str(REPO)) as repo:
        stages = {s.addressing: s for s in repo.index.stages}
    outs = {name: {str(Path(o.def_path)) for o in s.outs} for name, s in stages.items()}
    deps = {name: {str(Path(d.def_path)) for d in s.deps} for name, s in stages.items()}
    grid = cfg.grid
    for seed in grid.seeds:
        for variant in grid.variants:
            assert str(checkpoint_dir(grid, SFT, variant, seed) / "last.ckpt") in outs[f"sft@{variant}-{seed}"]
            assert str(evaluation_dir(grid, SFT, variant, seed) / "scenes.csv") in outs[
                f"evaluate_sft@{variant}-{seed}"]
        for variant in grid.rl_from:
            for credit in grid.credits:
                level, cell = rl_level(variant, credit), f"{variant}-{credit}-{seed}"
                assert str(checkpoint_dir(grid, RL, level, seed) / "last.ckpt") in outs[f"rl@{cell}"]
                assert str(checkpoint_dir(grid, SFT, variant, seed) / "last.ckpt") in deps[f"rl@{cell}"]
                assert str(evaluation_dir(grid, RL, level, seed) / "scenes.csv") in outs[f"evaluate_rl@{cell}"]
    assert str(final_checkpoint(grid)) in deps["evaluate"] and str(final_checkpoint(grid)) in deps["export"]
    assert str(Path(grid.out) / "evaluate") in deps["report"]
    for files in SWEEP_FILES.values():
        assert str(Path(cfg.eval.out) / files[0]) in deps["report"]


def run_report_stage(root: Path) -> GridConfig:
    """The report stage on the hand-made grid, a final evaluation's sweep files and a prepared data folder, logging
    to root/mlflow.db; -> the grid."""
    from stages import report

    grid = hand_made_grid(root)
    final = root / "final"
    for csv_name, png_name in SWEEP_FILES.values():
        (final / csv_name).parent.mkdir(parents=True, exist_ok=True)
        (final / csv_name).write_text("k_edit,pdms\n0,50.0\n")
        (final / png_name).write_bytes(b"\x89PNG fake")
    write_shards(root / "data", [driving_sample(0, "train"), driving_sample(1, "test")])
    report.main([f"grid.out={grid.out}", f"grid.report={grid.report}", "grid.variants=[dlm,sap]",
                 f"eval.out={final}", f"data.out={root / 'data'}", "eval.bootstrap_resamples=100",
                 f"tracking.tracking_uri=sqlite:///{root / 'mlflow.db'}"])
    return grid


def test_the_report_stage_writes_the_tables_figures_and_metrics(tmp_path, monkeypatch):

    monkeypatch.delenv("DVC_STAGE", raising=False)
    grid = run_report_stage(tmp_path)
    out = Path(grid.report)
    for name in ("table3_components", "table1_autoedit", "credit_ablation"):
        assert (out / f"{name}.md").is_file() and (out / f"figures/{name}.png").stat().st_size > 1000
        with open(out / f"{name}.csv") as f:
            assert len(list(csv.DictReader(f))) == (2 if name == "credit_ablation" else 3)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["table3_components"]["rl-sap-composed"]["delta_vs_above_mean"] == pytest.approx(10.0)
    assert (out / "sweeps/draft_edit.csv").read_text() == "k_edit,pdms\n0,50.0\n"
    page = (out / "report.md").read_text()
    assert "Table 3" in page and "figures/draft_edit.png" in page and "4 test scenes per cell" in page

    import mlflow

    (run,) = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").search_runs(
        [mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").get_experiment_by_name("reflectdrive2")
         .experiment_id])
    assert run.data.metrics["report/table1_autoedit/rl-sap-composed/autoedit_gain_mean"] == pytest.approx(5.0)


def test_under_dvc_the_report_gives_its_tables_to_the_pipeline_run_and_ends_it(tmp_path, monkeypatch):
    import mlflow

    from pipeline import tracking

    monkeypatch.setattr(tracking, "_opened", {})
    monkeypatch.setenv("DVC_STAGE", "report")
    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    run_report_stage(tmp_path)
    client = mlflow.MlflowClient(store)
    runs = client.search_runs([client.get_experiment_by_name("reflectdrive2").experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("stage") == "pipeline"]
    (child,) = [r for r in runs if r.data.tags.get("stage") == "report"]
    assert child.data.tags["mlflow.parentRunId"] == parent.info.run_id and parent.info.status == "FINISHED"
    assert parent.data.metrics["report/table3_components/sft-sap/delta_vs_above_mean"] == pytest.approx(10.0)
    assert "Table 3" in parent.data.tags["mlflow.note.content"]
