"""Stage `export`: the trained planner as ONNX graphs, checked against the checkpoint on test scenes and timed.

    python -m stages.export [recipe.yaml ...] [key=value ...]
                            e.g. export.checkpoint=outputs/rl/last.ckpt export.out=outputs/export_rl

Writes prompt.onnx, prefill.onnx and actions.onnx (pipeline.deploy), then, on export.runtime (onnxruntime's CPU, CUDA or
TensorRT FP16 provider; auto: the fastest this machine has, each one it lacks named with the reason):

- parity.json: the largest logit and K/V differences and the shares of identical goals, drafts and final plans
  (greedy, export.n_goals goals) of full and ASD lite frames on the first export.check_scenes test scenes of
  data.out;
- latency.json: p50 / p90 / p99 per frame of full frames, lite frames and their alternating average on the first
  export.latency_scenes test scenes (0: the check scenes), with the machine.

Logs the figures and the files to MLflow, then fails (exit status 1, one line per miss) when a parity figure is
outside its export.parity_* tolerance or a frame kind's p90 over its export.latency_budget_ms.
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time
from pathlib import Path

from data_prep import shards
from pipeline.config import Config
from pipeline.errors import BudgetError, DataError
from pipeline.tracking import open_store
from stages.common import exit_on, parse_args, refuse_settings_the_checkpoint_decides

PARITY_FILE, LATENCY_FILE = "parity.json", "latency.json"
MISSED_STATUS = 1  # a measurement missed its budget (2 is a user error: bad settings or input)


def _log_run(cfg: Config, parity: dict, latency: dict, files: list[Path]) -> None:
    import mlflow

    from pipeline.tracking import metric_names, start_run

    with start_run(cfg, "export", tags={"checkpoint": cfg.export.checkpoint, "runtime": parity["runtime"]}):
        mlflow.log_metrics(metric_names(parity, "export") | metric_names(latency, "export/latency"))
        for path in files:
            mlflow.log_artifact(str(path), artifact_path="onnx")


def main(argv: list[str] | None = None) -> None:
    cfg = parse_args(argv)
    import torch

    from pipeline.deploy import OnnxPlanner, export_onnx, parity_report
    from pipeline.deploy.checks import JUDGED_QUANTILE, latency_misses, parity_misses
    from pipeline.deploy.latency import latency_report
    from pipeline.deploy.runtime import pick_runtime, runtimes
    from pipeline.io import atomic_write_json
    from pipeline.model.checkpoint import load_planner
    from pipeline.model.inputs import inputs_from_samples

    ex, out = cfg.export, Path(cfg.export.out)
    with exit_on():
        open_store(cfg)  # the MLflow store answers, before any work
        wanted = max(ex.check_scenes, ex.latency_scenes)
        samples = list(itertools.islice(shards.read_samples(cfg.data.out, "test"), wanted))
        if not samples:
            raise DataError(cfg.data.out, "splits.test", "test samples to check the export on, found none")
        planner, trained = load_planner(ex.checkpoint, map_location="cpu")
        refuse_settings_the_checkpoint_decides(cfg, trained, ex.checkpoint, argv)
        inputs = inputs_from_samples(samples, planner.spec)
        available = runtimes(out / "tensorrt")
        chosen = pick_runtime(ex.runtime, available)
    for other in available.values():
        if other.unavailable:
            print(other.unavailable, file=sys.stderr)
    print(f"checking and timing the export on {chosen.name}", file=sys.stderr)
    start = time.perf_counter()
    files = export_onnx(planner, out)
    runtime = OnnxPlanner.load(out, planner.spec, planner.tokenizer, providers=chosen.providers)
    on = {"checkpoint": ex.checkpoint, "runtime": chosen.name, "providers": runtime.providers,
          "runtimes": {name: r.unavailable or "available" for name, r in available.items()}}

    def first(n: int):
        return inputs.select(torch.arange(min(n, inputs.batch_size)))

    parity = parity_report(planner, runtime, first(ex.check_scenes),
                           dataclasses.replace(cfg.decode, n_goals=ex.n_goals))
    parity.update(on, seconds=time.perf_counter() - start,
                  bytes={p.name: p.stat().st_size for p in files.files})
    latency = latency_report(runtime, first(ex.latency_scenes or ex.check_scenes), cfg.decode, ex.latency_warmup,
                             ex.latency_rounds)
    latency.update(on, judged_on=JUDGED_QUANTILE, budget_ms=dict(ex.latency_budget_ms))
    parity["missed"] = parity_misses(parity, ex, chosen.name)
    latency["missed"] = latency_misses(latency, ex, chosen.name)
    atomic_write_json(out / PARITY_FILE, parity)
    atomic_write_json(out / LATENCY_FILE, latency)
    for key, value in (parity | {"latency": latency}).items():
        print(f"{key}: {value}")
    print(f"-> {out}", file=sys.stderr)
    _log_run(cfg, parity, latency, [*files.files, out / PARITY_FILE, out / LATENCY_FILE])
    with exit_on((BudgetError,), code=MISSED_STATUS):
        if parity["missed"] or latency["missed"]:
            raise BudgetError("; ".join(parity["missed"] + latency["missed"]))


if __name__ == "__main__":
    main()
