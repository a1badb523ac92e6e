"""Planner checkpoints: Lightning checkpoints (or the RL stage's, in the same layout) whose hyper_parameters hold
the full config the planner was built from and whose state_dict holds its weights under `model.`.

    planner, cfg = load_planner("outputs/sft/last.ckpt")     # eval mode, on map_location
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch

from pipeline.config import Config, config_from_dict
from pipeline.errors import DataError
from pipeline.model.planner import Planner, build_planner

_PREFIX = "model."


def _load(path: Path, map_location: Any, mmap: bool) -> Any:
    """torch.load of tensors only (weights_only: no pickled code runs), its failures named as bad input."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as e:
        if "Unsupported global" in str(e):
            raise DataError(str(path), "file", "a checkpoint of tensors and plain values; it holds pickled objects, "
                            "refused: unpickling them could run code", reason="refused_checkpoint") from None
        raise DataError(str(path), "file", "a checkpoint written by torch.save", reason="corrupt_checkpoint") from None
    except (RuntimeError, KeyError, EOFError, OSError) as e:  # a truncated zip, a text file, a folder
        detail = str(e).splitlines()[0][:120] if str(e) else type(e).__name__
        raise DataError(str(path), "file", f"a checkpoint written by torch.save ({type(e).__name__}: {detail})",
                        reason="corrupt_checkpoint") from None


def read_checkpoint(path: str | Path, map_location: Any = "cpu", mmap: bool = False) -> dict:
    """The checkpoint dict (tensors only, no pickled code), checked to be a planner checkpoint. A missing file
    raises FileNotFoundError, anything else that is not one DataError naming the file and what is wrong. `mmap`
    maps the tensors instead of reading them (for a look at the config alone)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    ckpt = _load(path, map_location, mmap)
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("hyper_parameters", {}).get("config"), dict) \
            or "state_dict" not in ckpt:
        raise DataError(str(path), "hyper_parameters.config / state_dict", "a planner checkpoint written by "
                        "pipeline.training or the RL stage (the full config in its hyper_parameters)",
                        reason="not_a_planner_checkpoint")
    return ckpt


def checkpoint_config(ckpt: dict, source: str = "checkpoint") -> Config:
    return config_from_dict(ckpt["hyper_parameters"]["config"], f"{source}: hyper_parameters.config")


def trained_config(path: str | Path) -> Config:
    """The config a checkpoint was trained with, its tensors mapped rather than read."""
    return checkpoint_config(read_checkpoint(path, mmap=True), str(path))


def load_planner(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[Planner, Config]:
    """The trained planner (eval mode, on the device `map_location`) and the config it was trained with."""
    ckpt = read_checkpoint(path, map_location)
    cfg = checkpoint_config(ckpt, str(path))
    planner = build_planner(cfg)
    state = {k[len(_PREFIX):]: v for k, v in ckpt["state_dict"].items() if k.startswith(_PREFIX)}
    try:
        planner.load_state_dict(state)
    except RuntimeError as e:
        raise DataError(str(path), "state_dict", f"weights that fit the planner its config builds ({e})",
                        reason="not_a_planner_checkpoint") from None
    return planner.to(map_location).eval(), cfg
