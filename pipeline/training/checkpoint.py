"""What training adds to planner checkpoints (pipeline.model.checkpoint reads them): the `sft_run` record (the
MLflow run id, the data folder and its manifest's content hash) and the checkpoint a `*.resume` setting names."""

from __future__ import annotations

from pathlib import Path

from pipeline.model.checkpoint import read_checkpoint

RUN_INFO = "sft_run"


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
