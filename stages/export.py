"""Stage `export`: the trained planner as ONNX graphs, checked against the checkpoint on test scenes.

    python -m stages.export [recipe.yaml ...] [key=value ...]
                            e.g. export.checkpoint=outputs/rl/last.ckpt export.out=outputs/export_rl

Writes prompt.onnx and actions.onnx (pipeline.deploy) and parity.json under export.out: the largest logit and
K/V differences and the fraction of identical goals, drafts and final plans (greedy, export.n_goals goals) on
the first export.check_scenes test scenes of data.out; logs the figures and the graphs to MLflow.
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time
from pathlib import Path

from data_prep import shards
from pipeline.config import Config
from pipeline.errors import DataError
from pipeline.tracking import open_store
from stages.common import exit_on, parse_args, refuse_settings_the_checkpoint_decides

PARITY_FILE = "parity.json"


def _log_run(cfg: Config, report: dict, files: list[Path]) -> None:
    import mlflow

    from pipeline.tracking import metric_names, start_run

    with start_run(cfg, "export", tags={"checkpoint": cfg.export.checkpoint}):
        mlflow.log_metrics(metric_names(report, "export"))
        for path in files:
            mlflow.log_artifact(str(path), artifact_path="onnx")


def main(argv: list[str] | None = None) -> None:
    cfg = parse_args(argv)
    from pipeline.deploy import OnnxPlanner, export_onnx, parity_report
    from pipeline.io import atomic_write_json
    from pipeline.model.checkpoint import load_planner
    from pipeline.model.inputs import inputs_from_samples

    with exit_on():
        open_store(cfg)  # the MLflow store answers, before any work
        samples = list(itertools.islice(shards.read_samples(cfg.data.out, "test"), cfg.export.check_scenes))
        if not samples:
            raise DataError(cfg.data.out, "splits.test", "test samples to check the export on, found none")
        planner, trained = load_planner(cfg.export.checkpoint, map_location="cpu")
        refuse_settings_the_checkpoint_decides(cfg, trained, cfg.export.checkpoint, argv)
        inputs = inputs_from_samples(samples, planner.spec)
    start = time.perf_counter()
    files = export_onnx(planner, cfg.export.out)
    runtime = OnnxPlanner.load(cfg.export.out, planner.spec, planner.tokenizer)
    report = parity_report(planner, runtime, inputs, dataclasses.replace(cfg.decode, n_goals=cfg.export.n_goals))
    report.update(checkpoint=cfg.export.checkpoint, seconds=time.perf_counter() - start,
                  bytes={p.name: p.stat().st_size for p in (files.prompt, files.actions)})
    atomic_write_json(Path(cfg.export.out) / PARITY_FILE, report)
    for key, value in report.items():
        print(f"{key}: {value}")
    print(f"-> {cfg.export.out}", file=sys.stderr)
    _log_run(cfg, report, [files.prompt, files.actions, Path(cfg.export.out) / PARITY_FILE])


if __name__ == "__main__":
    main()
