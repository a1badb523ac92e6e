"""The baselines stage: the human log, constant velocity and PDM-Closed scored with PDMS on a split."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from data_prep.shards import DatasetWriter, encode_sample
from pipeline.config import PDMSConfig, load_config
from pipeline.evaluation.baselines import BASELINE_LABELS, BASELINES, baseline_plans, evaluate_baselines, markdown_table
from pipeline.pdms import Scorer
from pipeline.pdms.synthetic import ObjectSpec, straight_road


def _stopped_car_ahead():
    """A parked car 30 m ahead in the ego's lane; the logged human brakes to a stop 10 m behind it."""
    sample = straight_road(ego_speed=10.0, objects=(ObjectSpec(x=30.0, y=0.0),), name="stopped_car")
    t = 0.5 * np.arange(1, 9)
    # constant deceleration from 10 m/s to rest at t = 3 s covers 15 m, then standing still
    x = np.where(t < 3.0, 10.0 * t - 10.0 / 6.0 * t**2, 15.0)
    expert = np.stack([x, np.zeros(8), np.zeros(8)], -1).astype(np.float32)
    return replace(sample, expert=expert)


def test_plans_are_the_log_constant_velocity_and_pdm_closed():
    sample, scorer = straight_road(ego_speed=8.0), Scorer()
    plans = baseline_plans(sample, scorer)
    assert plans.shape == (3, 8, 3)
    np.testing.assert_allclose(plans[0], sample.expert)
    np.testing.assert_allclose(plans[1][:, 0], 8.0 * 0.5 * np.arange(1, 9), atol=1e-9)  # 8 m/s straight ahead
    np.testing.assert_allclose(plans[1][:, 1:], 0.0, atol=1e-9)
    np.testing.assert_allclose(plans[2], scorer.pdm_closed_trajectory(sample))


def test_constant_velocity_hits_the_parked_car_and_the_human_does_not():
    summary = evaluate_baselines([_stopped_car_ahead()], PDMSConfig())
    assert summary["samples"] == 1
    assert summary["constant_velocity"]["nc"] == 0.0 and summary["constant_velocity"]["pdms"] == 0.0
    assert summary["human"]["nc"] == 100.0 and summary["human"]["dac"] == 100.0
    assert summary["pdm_closed"]["nc"] == 100.0  # IDM stops behind the leading object


def test_summary_is_the_mean_over_scenes_times_100_and_parallel_equals_serial():
    free = straight_road(ego_speed=10.0, name="free")  # constant velocity does not collide here
    samples = [free, _stopped_car_ahead()]
    serial = evaluate_baselines(samples, PDMSConfig(processes=1))
    assert serial["constant_velocity"]["nc"] == pytest.approx(50.0)
    per_scene = [evaluate_baselines([s], PDMSConfig())["human"]["pdms"] for s in samples]
    assert serial["human"]["pdms"] == pytest.approx(np.mean(per_scene))
    assert evaluate_baselines(samples, PDMSConfig(processes=2)) == serial


def test_empty_split_is_an_error():
    with pytest.raises(ValueError, match="empty"):
        evaluate_baselines([], PDMSConfig())


def test_markdown_table_rows_in_label_order():
    summary = {k: {m: 1.0 for m in ("nc", "dac", "ttc", "c", "ep", "pdms")} for k in BASELINES}
    lines = markdown_table(summary, BASELINE_LABELS).splitlines()
    assert lines[0].startswith("| Method | NC | DAC | TTC | C | EP | PDMS |")
    assert [line.split("|")[1].strip() for line in lines[2:]] == list(BASELINE_LABELS.values())


def test_stage_writes_metrics_table_and_mlflow_run(tmp_path):
    from stages.baselines import run

    data = tmp_path / "shards"
    with DatasetWriter(data, samples_per_shard=8) as writer:
        for s in (straight_road(ego_speed=10.0, name="a"), _stopped_car_ahead()):
            writer.write(encode_sample(s))
        writer.finish({}, {})
    cfg = load_config([f"data.out={data}", f"baselines.out={tmp_path / 'out'}",
                       f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlruns.db'}"])
    summary = run(cfg)
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["samples"] == 2 and metrics["constant_velocity"]["nc"] == pytest.approx(50.0)
    assert metrics == json.loads(json.dumps(summary))
    assert "| Constant velocity |" in (tmp_path / "out" / "table.md").read_text()

    import mlflow

    mlflow.set_tracking_uri(cfg.tracking.tracking_uri)
    runs = mlflow.search_runs(experiment_names=[cfg.tracking.experiment])
    assert len(runs) == 1 and runs["metrics.test/constant_velocity/nc"][0] == pytest.approx(50.0)
