"""Planner checkpoints: Lightning checkpoints (or the RL stage's, in the same layout) whose hyper_parameters hold
the full config the planner was built from and whose state_dict holds its weights under `model.`.

    planner, cfg = load_planner("outputs/sft/last.ckpt")     # eval mode, on map_location
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from pipeline.config import Config, config_from_dict
from pipeline.model.planner import Planner, build_planner

_PREFIX = "model."


def read_checkpoint(path: str | Path, map_location: Any = "cpu") -> dict:
    """The checkpoint dict (tensors only, no pickled code), checked to be an SFT checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt.get("hyper_parameters", {}).get("config"), dict) or "state_dict" not in ckpt:
        raise ValueError(f"{path}: hyper_parameters.config / state_dict: expected an SFT checkpoint written by "
                         "pipeline.training (the full config in its hyper_parameters)")
    return ckpt


def checkpoint_config(ckpt: dict, source: str = "checkpoint") -> Config:
    return config_from_dict(ckpt["hyper_parameters"]["config"], f"{source}: hyper_parameters.config")


def load_planner(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[Planner, Config]:
    """The trained planner (eval mode, on the device `map_location`) and the config it was trained with."""
    ckpt = read_checkpoint(path, map_location)
    cfg = checkpoint_config(ckpt, str(path))
    planner = build_planner(cfg)
    state = {k[len(_PREFIX):]: v for k, v in ckpt["state_dict"].items() if k.startswith(_PREFIX)}
    try:
        planner.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"{path}: state_dict does not fit the planner its config builds: {e}") from None
    return planner.to(map_location).eval(), cfg
