"""Which torch device a `*.device` setting names."""

from __future__ import annotations

import torch

from pipeline.errors import ConfigError


def resolve_device(name: str, setting: str = "device") -> torch.device:
    """auto: cuda when available, else cpu; otherwise the name as torch reads it (cpu, cuda, cuda:N), refused by
    `setting` when it names no device this machine has."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"{setting}={name}: expected auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda" and not (torch.cuda.is_available()
                                      and (device.index or 0) < torch.cuda.device_count()):
        raise ConfigError(f"{setting}={name}: this machine has {torch.cuda.device_count()} CUDA devices")
    return device
