"""Which torch device a `*.device` setting names."""

from __future__ import annotations

import torch


def resolve_device(name: str) -> torch.device:
    """auto: cuda when available, else cpu; otherwise the name as torch reads it (cpu, cuda, cuda:N)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
