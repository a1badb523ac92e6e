"""Lightning callbacks of the SFT run: the loss curve, step checkpoints and last.ckpt, the run record.

Order matters: LossCurve must come before StepCheckpoints, so that a checkpoint taken at the end of step s
already holds step s's row of the curve (Lightning calls callbacks in list order).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import lightning.pytorch as L
import torch

from pipeline.io import atomic_write_bytes
from pipeline.training.checkpoint import RUN_INFO


class LossCurve(L.Callback):
    """Rank 0's per-step loss terms -> a CSV for `dvc plots` (step, then the enabled terms). It travels in the
    checkpoints, so a resumed run's curve continues the original one; the file is rewritten (atomically) with
    every checkpoint and when training ends."""

    def __init__(self, path: str | Path, terms: list[str]):
        self.path, self.terms = Path(path), list(terms)
        self.rows: list[list[float]] = []

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        values = torch.stack([outputs["terms"][t] for t in self.terms]).float().cpu().tolist()
        # the step's index, 0-based like Lightning's logger steps (global_step already counts this step)
        self.rows.append([trainer.global_step - 1, *values])

    def state_dict(self) -> dict:
        return {"terms": self.terms, "rows": self.rows}

    def load_state_dict(self, state: dict) -> None:
        if sorted(state["terms"]) != sorted(self.terms):
            raise ValueError(f"loss curve: the checkpoint records terms {state['terms']}, this run has {self.terms} "
                             "(loss.use_* differ from the checkpoint's)")
        column = [1 + state["terms"].index(t) for t in self.terms]  # older checkpoints list the terms in another order
        self.rows = [[r[0], *(r[c] for c in column)] for r in state["rows"]]

    def write(self, trainer: L.Trainer) -> None:
        if not trainer.is_global_zero:
            return
        lines = [",".join(["step", *self.terms])]
        lines += [",".join([str(int(r[0]))] + [f"{v:.6g}" for v in r[1:]]) for r in self.rows]
        atomic_write_bytes(self.path, ("\n".join(lines) + "\n").encode())

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        self.write(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.write(trainer)


class StepCheckpoints(L.Callback):
    """`out/checkpoints/step-NNNNNN.ckpt` every `every` steps (0: none), and `out/last.ckpt`, the latest of them
    or the step training ended at. Lightning writes each file whole (to a temporary name, then moved)."""

    def __init__(self, out: str | Path, every: int):
        self.out, self.every = Path(out), every
        self.dir = self.out / "checkpoints"
        self.last = self.out / "last.ckpt"
        self._saved_step = -1

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:
            self.dir.mkdir(parents=True, exist_ok=True)  # a DVC output even when no step checkpoint is due

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        step = trainer.global_step
        if self.every > 0 and step % self.every == 0:
            path = self.dir / f"step-{step:06d}.ckpt"
            # every rank takes part; rank 0 writes, then all meet at a barrier
            trainer.save_checkpoint(path, weights_only=False)
            if trainer.is_global_zero:
                tmp = self.out / f".last.ckpt.{os.getpid()}.tmp"
                shutil.copyfile(path, tmp)
                os.replace(tmp, self.last)
            self._saved_step = step

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.global_step != self._saved_step:
            trainer.save_checkpoint(self.last, weights_only=False)
            self._saved_step = trainer.global_step


class RunRecord(L.Callback):
    """Writes the `sft_run` record into every checkpoint: the data it trains on and the MLflow run it logs to."""

    def __init__(self, data: dict):
        self.data = data

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        checkpoint[RUN_INFO] = {"data": self.data, "mlflow_run_id": getattr(trainer.logger, "run_id", None)}
