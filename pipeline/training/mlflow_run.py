"""MLflow for the SFT run: Lightning's MLFlowLogger on pipeline.tracking's store (per-step metrics from rank 0),
the run's params, and its results. A resumed run logs into the MLflow run its checkpoint names, when that run is
in the store, and is RUNNING again under this process's tags."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as L
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_only

from pipeline.config import Config, flat_params
from pipeline.tracking import artifact_location, open_store, process_tags, run_name, run_tags

_BATCH = 100  # MLflow takes at most 100 params per call


def _run_exists(uri: str, run_id: str) -> bool:
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    try:
        return MlflowClient(uri).get_run(run_id).info.lifecycle_stage == "active"
    except MlflowException:
        return False


def sft_logger(cfg: Config, resume_run_id: str | None = None) -> MLFlowLogger:
    """The run's logger, on the store pipeline.tracking.open_store checked (a store that does not answer stops the
    run here, before training)."""
    uri = open_store(cfg)
    run_id = resume_run_id if resume_run_id and _run_exists(uri, resume_run_id) else None
    if run_id:
        _reopen(uri, run_id)
    return MLFlowLogger(experiment_name=cfg.tracking.experiment, run_name=run_name("sft"), tracking_uri=uri,
                        tags=run_tags(cfg, uri, "sft"), artifact_location=artifact_location(uri), run_id=run_id)


@rank_zero_only
def _reopen(uri: str, run_id: str) -> None:
    """A resumed run is this process's now: RUNNING, under its host and pid (the run it continues may have been
    marked KILLED when its process died)."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    client.update_run(run_id, status="RUNNING")
    for key, value in process_tags().items():
        client.set_tag(run_id, key, value)


class MLflowParams(L.Callback):
    """At the start of training (rank 0): every config value as a param, the data's content hash and the
    checkpoint path as tags. Into a resumed run only the params it lacks go; values that changed since are
    recorded in an artifact (MLflow params cannot change)."""

    def __init__(self, cfg: Config, content_hash: str, checkpoint: Path):
        self.cfg, self.content_hash, self.checkpoint = cfg, content_hash, checkpoint

    @rank_zero_only
    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        from mlflow.entities import Param

        logger = trainer.logger
        if not isinstance(logger, MLFlowLogger):
            return
        client, run_id = logger.experiment, logger.run_id
        params = {k: str(v) for k, v in flat_params(self.cfg).items()}
        params["data.content_hash"] = self.content_hash
        existing = client.get_run(run_id).data.params
        new = [Param(k, v) for k, v in params.items() if k not in existing]
        for i in range(0, len(new), _BATCH):
            client.log_batch(run_id, params=new[i : i + _BATCH])
        changed = {k: {"logged": existing[k], "now": v} for k, v in params.items() if existing.get(k, v) != v}
        if changed:
            client.log_dict(run_id, changed, f"resumed/step-{trainer.global_step:06d}-changed-params.json")
        client.set_tag(run_id, "data.content_hash", self.content_hash)
        client.set_tag(run_id, "checkpoint", str(self.checkpoint.resolve()))


@rank_zero_only
def log_outputs(logger: MLFlowLogger, *paths: Path) -> None:
    """The run's output files (metrics, loss curve) as MLflow artifacts."""
    for path in paths:
        logger.experiment.log_artifact(logger.run_id, str(path))
