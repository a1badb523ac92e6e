"""What training adds to planner checkpoints (pipeline.model.checkpoint reads them): the `sft_run` record (the
MLflow run id, the data folder and its manifest's content hash; an RL checkpoint carries its SFT checkpoint's), the
`rl_run` record of an RL checkpoint (the folder its rollout scenes came from), and the checkpoint a `*.resume`
setting names."""

from __future__ import annotations

from pathlib import Path

from data_prep.shards import read_manifest
from pipeline.errors import ConfigError
from pipeline.model.checkpoint import read_checkpoint

RUN_INFO = "sft_run"
RL_RUN_INFO = "rl_run"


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


def start_fresh(out: str | Path, previous: list[Path], section: str, overwrite: bool) -> None:
    """A fresh run (no `<section>.resume`) into `out`, which may hold the checkpoints `previous` of an earlier
    run: refused, naming the folder and the settings that continue or replace it, unless `overwrite`, when they
    are removed (every rank of a distributed run may call this)."""
    found = [p for p in previous if p.exists()]
    if found and not overwrite:
        more = f" and {len(found) - 1} more" if len(found) > 1 else ""
        raise ConfigError(f"{section}.out={out}: holds a previous run's checkpoints ({found[0].name}{more}); "
                          f"{section}.resume=last continues that run, {section}.overwrite=true replaces it")
    for path in found:
        path.unlink(missing_ok=True)


def run_info(path: str | Path) -> dict:
    """The checkpoint's `sft_run` record ({} when it has none); the weights are mapped, not read."""
    return dict(read_checkpoint(path, mmap=True).get(RUN_INFO) or {})


def folder_record(location: str) -> dict:
    """A prepared folder as the run records name it: its location and its manifest's content hash."""
    return {"location": location, "content_hash": read_manifest(location)["content_hash"]}
