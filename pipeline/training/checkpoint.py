"""SFT checkpoints: Lightning checkpoints whose hyper_parameters hold the full config they were trained with.

    planner, cfg = load_planner("outputs/sft/last.ckpt")     # eval mode, on map_location

Besides Lightning's keys (state_dict with the planner under `model.`, optimizer, scheduler, loops, callbacks)
a checkpoint carries `sft_run`: the MLflow run id, the data folder and its manifest's content hash.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pipeline.config import Config
from pipeline.model.planner import Planner, build_planner

RUN_INFO = "sft_run"
_PREFIX = "model."


def config_from_dict(values: dict, source: str = "config") -> Config:
    """A plain dict (as `to_dict` writes it) -> the validated, read-only Config; `source` names it in errors."""
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(Config), values)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or "?"
        raise ValueError(f"{source}: config setting '{key}' does not fit the current schema: "
                         f"{str(e).splitlines()[0]}") from None
    OmegaConf.set_readonly(cfg, True)
    return cfg  # type: ignore[return-value]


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


def resume_checkpoint(resume: str, out: str | Path, last: str, setting: str,
                      missing: type[Exception] = FileNotFoundError) -> Path | None:
    """The checkpoint a `*.resume` setting names ('' = a fresh run, "last" = out/last, else a path), raising
    `missing` naming the setting where no checkpoint is there."""
    if not resume:
        return None
    path = Path(out) / last if resume == "last" else Path(resume)
    if not path.is_file():
        raise missing(f"{setting}={resume!r}: no checkpoint at {path}")
    return path


def run_info(path: str | Path) -> dict:
    """The checkpoint's `sft_run` record ({} when it has none)."""
    return dict(read_checkpoint(path).get(RUN_INFO) or {})
