"""MLflow helpers: one place that decides where runs go and how a stage opens one."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from pipeline.config import Config, flat_params

REPO_ROOT = Path(__file__).resolve().parent.parent


def tracking_uri(cfg: Config) -> str:
    if cfg.tracking.tracking_uri:
        return cfg.tracking.tracking_uri
    return os.environ.get("MLFLOW_TRACKING_URI", f"sqlite:///{REPO_ROOT / 'mlruns.db'}")


@contextlib.contextmanager
def start_run(cfg: Config, stage: str, tags: dict | None = None) -> Iterator[object]:
    """Open an MLflow run named after the stage, with every config value logged as a param."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    import mlflow

    mlflow.set_tracking_uri(tracking_uri(cfg))
    if mlflow.get_experiment_by_name(cfg.tracking.experiment) is None:
        mlflow.create_experiment(
            cfg.tracking.experiment, artifact_location=(REPO_ROOT / "mlartifacts").as_uri()
        )
    mlflow.set_experiment(cfg.tracking.experiment)
    with mlflow.start_run(run_name=stage, tags={"stage": stage, **(tags or {})}) as run:
        params = flat_params(cfg)
        for i in range(0, len(params), 100):  # MLflow takes at most 100 params per batch
            mlflow.log_params(dict(list(params.items())[i : i + 100]))
        yield run
