"""Stage `report`: the ablation grid's tables (Table 3, Table 1, the credit ablation) from every cell's
evaluation, with paired PDMS differences and cluster-bootstrap intervals over egos, the seeds' spread and the
final checkpoint's sweeps.

    python -m stages.report [recipe.yaml ...] [key=value ...]

Reads grid.out/evaluate/<cell>/scenes.csv for every cell of cfg.grid, eval.out's sweeps and data.out's
manifest; writes grid.report (pipeline.evaluation.grid_report). Under DVC it also logs the tables to the
pipeline's parent run in MLflow and ends that run.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from data_prep.shards import read_manifest
from pipeline.config import Config, flat_params
from pipeline.errors import ConfigError
from pipeline.evaluation.grid import build_tables, read_row, table_rows
from pipeline.evaluation.grid_report import Provenance, table_metrics, write_report
from pipeline.provenance import commit_description, machine_description
from pipeline.tracking import PARENT_TAG, metric_names, open_store, start_run
from stages.common import exit_on, parse_args


def settings_line(cfg: Config) -> str:
    """The settings that differ from the schema's defaults, as key=value ('defaults' when none do)."""
    default = flat_params(Config())
    changed = [f"{k}={v}" for k, v in flat_params(cfg).items() if default.get(k) != v]
    return "`" + " ".join(changed) + "`" if changed else "the defaults (params.yaml)"


def _log(cfg: Config, metrics: dict, files: list[Path], provenance: Provenance) -> None:
    """The report's run; under DVC also its parent, the pipeline's run, which gets the tables too and ends here."""
    import mlflow

    named = metric_names(metrics, "report")
    report_md = Path(cfg.grid.report) / "report.md"
    with start_run(cfg, "report", tags={"data.content_hash": provenance.data_hash}) as run:
        mlflow.log_metrics(named)
        for path in files:
            folder = path.parent.relative_to(cfg.grid.report).as_posix()
            mlflow.log_artifact(str(path), artifact_path=None if folder == "." else folder)
        uri, parent = mlflow.get_tracking_uri(), run.data.tags.get(PARENT_TAG)
    if parent:
        client = mlflow.MlflowClient(uri)
        now = int(time.time() * 1000)
        client.log_batch(parent, metrics=[mlflow.entities.Metric(k, v, now, 0) for k, v in named.items()])
        client.log_artifact(parent, str(report_md))
        client.set_tag(parent, "pipeline.data_hash", provenance.data_hash)
        client.set_tag(parent, "mlflow.note.content", report_md.read_text())
        client.set_terminated(parent, "FINISHED")
        print(f"MLflow: pipeline run {parent}, report run {run.info.run_id}", file=sys.stderr)


def main(argv: list[str] | None = None) -> None:
    cfg = parse_args(argv)
    with exit_on():
        open_store(cfg)  # the MLflow store answers, before any work
        if cfg.eval.bootstrap_resamples < 1:
            raise ConfigError("eval.bootstrap_resamples: expected >= 1 for the report's intervals, got "
                              f"{cfg.eval.bootstrap_resamples}")
        scores = {row.key: read_row(row) for row in table_rows(cfg.grid)}
        tables = build_tables(cfg.grid, scores, cfg.eval.bootstrap_resamples, cfg.eval.seed)
        first = next(iter(scores.values()))
        provenance = Provenance(commit_description(), read_manifest(cfg.data.out)["content_hash"],
                                settings_line(cfg), machine_description(), len(first.keys), cfg.grid.seeds,
                                cfg.eval.bootstrap_resamples)
        files = write_report(tables, Path(cfg.grid.report), Path(cfg.eval.out), provenance)
    for table in tables:
        print(f"{table.title}\n{table.markdown}")
    _log(cfg, table_metrics(tables), files, provenance)


if __name__ == "__main__":
    main()
