"""SFT training throughput and peak memory for a model size (default `tiny`) on this machine.

    .venv/bin/python benchmarks/bench_train.py [--data data/shards] [--steps 40] [--warmup 5] [key=value ...]

Three figures, each after warm-up steps that stay out of the timing:
- model: forward + backward + AdamW step of L_sup on one pre-built batch (no data loading);
- data: batches per second out of the training DataLoader (decode, collation, DAC cost fields) alone;
- train: the Lightning fit loop end to end (loader + model + optimizer + logging), samples per second.
Peak memory: the process's peak RSS (and that of its DataLoader workers), and torch.cuda.max_memory_allocated
on a GPU. Writes outputs/benchmarks/train.json (or --out).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import lightning.pytorch as L
import torch

from pipeline.config import load_config, to_dict
from pipeline.model.planner import parameter_counts
from pipeline.training.datamodule import SFTDataModule
from pipeline.training.fit import make_trainer
from pipeline.training.module import PlannerModule

REPO = Path(__file__).resolve().parent.parent


class StepClock(L.Callback):
    """Wall time of every training step, measured between consecutive step ends."""

    def __init__(self):
        self.ends: list[float] = []

    def on_train_batch_end(self, trainer, *args) -> None:
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        self.ends.append(time.perf_counter())


def _rss_mib(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024  # Linux reports KiB


def bench_model(module: PlannerModule, batch, steps: int, warmup: int, device: torch.device) -> float:
    module = module.to(device).train()
    batch = batch.to(device)
    optimizer = module.configure_optimizers()["optimizer"]
    times = []
    for i in range(warmup + steps):
        start = time.perf_counter()
        out = module.objective(module.model, batch.inputs, batch.targets, torch.Generator(device).manual_seed(i))
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return batch.size * steps / sum(times[warmup:])


def bench_data(dm: SFTDataModule, batches: int, warmup: int) -> tuple[float, float]:
    loader = iter(dm.train_dataloader())
    for _ in range(warmup):
        next(loader)
    start = time.perf_counter()
    n = sum(b.size for b in itertools.islice(loader, batches))
    seconds = time.perf_counter() - start
    del loader  # shuts the workers down, so RUSAGE_CHILDREN includes them
    return batches / seconds, n / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="data/shards", help="a prepared folder (data.out)")
    parser.add_argument("--steps", type=int, default=40, help="timed steps per figure")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--out", default=str(REPO / "outputs" / "benchmarks" / "train.json"))
    parser.add_argument("overrides", nargs="*", help="config overrides, key=value (model.size, train.batch_size...)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config([f"data.out={args.data}", f"train.out={tmp}", f"train.max_steps={args.warmup + args.steps}",
                           "train.checkpoint_every=0", *args.overrides])
        if cfg.train.torch_threads:
            torch.set_num_threads(cfg.train.torch_threads)
        torch.manual_seed(cfg.train.seed)
        module = PlannerModule(to_dict(cfg))
        trainer = make_trainer(cfg, [clock := StepClock()], logger=None)
        dm = SFTDataModule(cfg)
        dm.trainer = trainer
        dm.setup("fit")
        batch = next(iter(dm.train_dataloader()))
        device = trainer.strategy.root_device

        model_sps = bench_model(module, batch, args.steps, args.warmup, device)
        data_bps, data_sps = bench_data(dm, args.steps, args.warmup)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        torch.manual_seed(cfg.train.seed)
        module = PlannerModule(to_dict(cfg))
        trainer.fit(module, datamodule=SFTDataModule(cfg))
        step_s = [b - a for a, b in zip(clock.ends[args.warmup - 1 :], clock.ends[args.warmup:])]
    t = cfg.train
    result = {
        "data": args.data,
        "overrides": args.overrides,
        "model_size": cfg.model.size,
        "parameters": parameter_counts(module.model)["total"],
        "batch_size": t.batch_size,
        "num_workers": t.num_workers,
        "loss_terms": [n for n in ("dlm", "sap", "field") if getattr(cfg.loss, f"use_{n}")],
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "timed_steps": len(step_s),
        "model_samples_per_s": model_sps,
        "data_batches_per_s": data_bps,
        "data_samples_per_s": data_sps,
        "train_samples_per_s": t.batch_size * len(step_s) / sum(step_s),
        "train_step_s_median": sorted(step_s)[len(step_s) // 2],
        "peak_rss_mib": _rss_mib(resource.RUSAGE_SELF),
        "peak_rss_workers_mib": _rss_mib(resource.RUSAGE_CHILDREN),
    }
    if device.type == "cuda":
        result["cuda_max_memory_allocated_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
