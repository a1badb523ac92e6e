"""The SFT run: train the planner on a prepared folder, validate on its test split, write the results.

    result = train_sft(load_config([...]))     # -> out/last.ckpt, out/metrics.json, out/loss_curve.csv
    result = fit_sft(cfg)                      # the same on train.backend: here, or on Ray Train workers

`train.resume` ("last" or a checkpoint path) continues a run: weights, optimizer, schedule, step, the data
stream's position and the loss curve come from the checkpoint, so N steps + resume + N steps give the weights
of 2N uninterrupted steps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import lightning.pytorch as L
import torch
from lightning.pytorch.utilities import rank_zero_warn

from pipeline.config import Config, TrainBackend, flat_params, to_dict
from pipeline.errors import ConfigError
from pipeline.io import atomic_write_json
from pipeline.model.checkpoint import checkpoint_config, read_checkpoint
from pipeline.training.callbacks import LossCurve, RunRecord, StepCheckpoints
from pipeline.training.checkpoint import RUN_INFO, folder_record, resume_checkpoint, start_fresh
from pipeline.training.datamodule import SFTDataModule
from pipeline.training.module import PlannerModule

METRICS = "metrics.json"
LOSS_CURVE = "loss_curve.csv"
LAST = "last.ckpt"
# Settings that, when changed, make a resumed run a different run (data order, objective, optimisation).
_SAME_RUN = ("data", "tokens", "model", "loss", "train.batch_size", "train.lr", "train.weight_decay",
             "train.warmup_steps", "train.min_lr_ratio", "train.max_steps", "train.seed", "train.shuffle_buffer",
             "train.mirror_prob", "train.num_workers", "train.gradient_clip_val", "train.precision",
             "train.stream_parts", "train.mix")


@dataclass(frozen=True)
class SFTResult:
    checkpoint: Path  # out/last.ckpt
    metrics: dict  # as written to out/metrics.json
    steps: int


def resume_path(cfg: Config) -> Path | None:
    return resume_checkpoint(cfg.train.resume, cfg.train.out, LAST, "train.resume", missing=ConfigError)


def data_record(cfg: Config) -> dict:
    """What the run trains on, for its checkpoints and metrics.json: data.out and its manifest's content hash, and
    with train.mix each folder of the mix, its content hash and share."""
    data = folder_record(cfg.data.out)
    if cfg.train.mix:
        data["mix"] = [{**folder_record(m.out), "share": m.share} for m in cfg.train.mix]
    return data


def _check_resume(cfg: Config, path: Path, data: dict) -> dict:
    """The checkpoint's run record, after checking that it trained on the same data; warns about settings that
    differ from the checkpoint's."""
    ckpt = read_checkpoint(path)
    info = dict(ckpt.get(RUN_INFO) or {})
    recorded = info.get("data", {})
    was = recorded.get("content_hash")
    if was != data["content_hash"]:
        raise ConfigError(f"train.resume: {path} was trained on data with content hash {was}, "
                          f"{cfg.data.out} now has {data['content_hash']}")
    was_mix = {m["location"]: m["content_hash"] for m in recorded.get("mix", [])}
    now_mix = {m["location"]: m["content_hash"] for m in data.get("mix", [])}
    if was_mix != now_mix:
        raise ConfigError(f"train.resume: {path} was trained on the mix {was_mix or 'none'} (folder: content hash), "
                          f"train.mix now gives {now_mix or 'none'}")
    before, now = flat_params(checkpoint_config(ckpt, str(path))), flat_params(cfg)
    changed = sorted(k for k in now if k.startswith(_SAME_RUN) and before.get(k) != now[k])
    if changed:
        rank_zero_warn(f"resuming {path} with settings that differ from its own: "
                       + ", ".join(f"{k}: {before.get(k)!r} -> {now[k]!r}" for k in changed)
                       + " (the run continues, but it is not the run the checkpoint started)")
    return info


def make_trainer(cfg: Config, callbacks: Sequence[L.Callback], logger, strategy: L.strategies.Strategy | None = None,
                 plugins: Sequence = ()) -> L.Trainer:
    """The Lightning Trainer of cfg.train; `strategy` and `plugins` (a launcher's own, e.g. Ray Train's) replace
    train.strategy."""
    t = cfg.train
    periodic = t.val_every > 0
    return L.Trainer(
        accelerator=t.accelerator, devices=t.devices, num_nodes=t.num_nodes, strategy=strategy or t.strategy,
        plugins=list(plugins) or None,
        precision=t.precision, gradient_clip_val=t.gradient_clip_val or None, max_steps=t.max_steps, max_epochs=-1,
        logger=logger if logger is not None else False, callbacks=list(callbacks), enable_checkpointing=False,
        log_every_n_steps=t.log_every, val_check_interval=t.val_every if periodic else None,
        check_val_every_n_epoch=None if periodic else 1, limit_val_batches=(t.val_batches or 1.0) if periodic else 0,
        num_sanity_val_steps=0, use_distributed_sampler=False, default_root_dir=t.out,
    )


def _finite(values: dict) -> dict:
    return {k: float(v) for k, v in values.items() if math.isfinite(float(v))}


def fit_sft(cfg: Config, *, tracking: bool = True) -> SFTResult:
    """train_sft in this process (train.backend=lightning, whose launcher may start more ranks), or on
    train.workers Ray Train workers (ray)."""
    if cfg.train.backend == TrainBackend.ray:
        from pipeline.training.ray_train import train_on_ray

        return train_on_ray(cfg, tracking=tracking)
    return train_sft(cfg, tracking=tracking)


def train_sft(cfg: Config, *, tracking: bool = True, callbacks: Sequence[L.Callback] = (),
              strategy: L.strategies.Strategy | None = None, plugins: Sequence = ()) -> SFTResult:
    """Train (or resume), validate on the whole test split, write out/metrics.json and out/loss_curve.csv.
    With `tracking`, everything goes to MLflow too. `callbacks` are added after the run's own; `strategy` and
    `plugins` go to make_trainer. A test metric without any data (NaN: e.g. the field loss when no test sample has
    drivable area on the grid) is left out."""
    out = Path(cfg.train.out)
    data = data_record(cfg)
    resume = resume_path(cfg)
    info = _check_resume(cfg, resume, data) if resume else {}
    if resume is None:
        start_fresh(out, [out / LAST, *sorted((out / "checkpoints").glob("step-*.ckpt"))], "train",
                    cfg.train.overwrite)
    if cfg.train.torch_threads:
        torch.set_num_threads(cfg.train.torch_threads)
    if torch.cuda.is_available():
        torch.set_float32_matmul_precision("high")  # TF32 matmuls on tensor cores

    torch.manual_seed(cfg.train.seed)  # the initial weights (a resumed run overwrites them)
    module = PlannerModule(to_dict(cfg))
    datamodule = SFTDataModule(cfg)
    curve = LossCurve(out / LOSS_CURVE, module.loss_terms)
    own: list[L.Callback] = [curve, StepCheckpoints(out, cfg.train.checkpoint_every), RunRecord(data)]
    logger = None
    if tracking:
        from pipeline.training.mlflow_run import MLflowParams, sft_logger

        logger = sft_logger(cfg, info.get("mlflow_run_id"))
        own.append(MLflowParams(cfg, data["content_hash"], out / LAST))
    trainer = make_trainer(cfg, [*own, *callbacks], logger, strategy, plugins)
    trainer.fit(module, datamodule=datamodule, ckpt_path=resume, weights_only=True)

    trainer.limit_val_batches = 1.0  # the final validation reads the whole test split
    test = trainer.validate(module, datamodule=datamodule, verbose=False)[0]
    t = cfg.train
    metrics = {
        "test": _finite({k.removeprefix("val/"): v for k, v in test.items()}),
        "train": {"steps": trainer.global_step, "samples": trainer.global_step * t.batch_size * trainer.world_size,
                  "last": dict(zip(["step", *curve.terms], curve.rows[-1])) if curve.rows else {}},
        "data": data,
    }
    if trainer.is_global_zero:
        atomic_write_json(out / METRICS, metrics)
        if logger is not None:
            from pipeline.training.mlflow_run import log_outputs

            log_outputs(logger, out / METRICS, out / LOSS_CURVE)
    return SFTResult(out / LAST, metrics, trainer.global_step)
