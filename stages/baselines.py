"""DVC stage `baselines`: the human log, constant velocity and PDM-Closed scored with PDMS on the test split.

    python -m stages.baselines [key=value ...]
writes baselines.out/metrics.json (metrics) and baselines.out/table.md, and logs both to MLflow.
"""

from __future__ import annotations

import itertools
from pathlib import Path

from tqdm import tqdm

from data_prep.shards import read_manifest, read_samples
from pipeline.config import Config
from pipeline.evaluation.baselines import BASELINE_LABELS, evaluate_baselines, markdown_table
from pipeline.io import atomic_write_bytes, atomic_write_json
from pipeline.tracking import metric_names, open_store, start_run
from stages.common import exit_on, parse_args


def run(cfg: Config) -> dict:
    manifest = read_manifest(cfg.data.out)
    total = manifest["splits"].get("test", {}).get("samples", 0)
    samples = read_samples(cfg.data.out, "test")
    if cfg.baselines.max_samples > 0:
        samples = itertools.islice(samples, cfg.baselines.max_samples)
        total = min(total, cfg.baselines.max_samples)
    with tqdm(total=total, desc="baselines", unit="scene") as bar:
        summary = evaluate_baselines(samples, cfg.pdms, progress=bar.update)
    summary["data_hash"] = manifest.get("content_hash")
    table = markdown_table(summary, BASELINE_LABELS)
    out = Path(cfg.baselines.out)
    atomic_write_json(out / "metrics.json", summary)
    atomic_write_bytes(out / "table.md", table.encode())
    with start_run(cfg, "baselines", tags={"data_hash": str(summary["data_hash"])}):
        import mlflow

        mlflow.log_metrics(metric_names(summary, "test"))
        mlflow.log_text(table, "baselines_table.md")
    print(table)
    return summary


def main(argv: list[str] | None = None) -> None:
    cfg = parse_args(argv)
    with exit_on():
        open_store(cfg)  # the MLflow store answers, before any work
        run(cfg)


if __name__ == "__main__":
    main()
