"""Supervised training of the planner: Lightning module, webdataset DataModule, checkpoints, the SFT run."""

from pipeline.training.batches import Batch, BatchCollator, SplitBatches, TrainBatches
from pipeline.training.checkpoint import load_planner
from pipeline.training.datamodule import SFTDataModule
from pipeline.training.fit import SFTResult, train_sft
from pipeline.training.module import PlannerModule

__all__ = ["Batch", "BatchCollator", "PlannerModule", "SFTDataModule", "SFTResult", "SplitBatches", "TrainBatches",
           "load_planner", "train_sft"]
