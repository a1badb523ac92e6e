"""Not a DVC stage: render the README's headline results from the default pipeline's outputs.

    python -m stages.results [recipe.yaml ...] [key=value ...]      (make results)

Reads eval.out/table.md and metrics.json and data.out/manifest.json, and rewrites the part of README.md between
its results markers (pipeline.evaluation.results); everything else on the page stays as it is.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from data_prep.shards import read_manifest
from pipeline.evaluation.results import between_markers, headline
from pipeline.io import atomic_write_bytes
from stages.common import exit_on, parse_args

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"


def _commit() -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout

    dirty = bool(git("status", "--porcelain", "--untracked-files=no").strip())
    return git("rev-parse", "--short", "HEAD").strip() + (" with uncommitted changes" if dirty else "")


def main(argv: list[str] | None = None) -> None:
    cfg = parse_args(argv)
    out = Path(cfg.eval.out)
    with exit_on((FileNotFoundError, ValueError, subprocess.CalledProcessError), 2):
        table = (out / "table.md").read_text()
        samples = json.loads((out / "metrics.json").read_text())["samples"]
        body = headline(table, samples, read_manifest(cfg.data.out)["content_hash"], cfg.eval.checkpoint, _commit())
        page = between_markers(README.read_text(), body, str(README))
    atomic_write_bytes(README, page.encode())
    print(f"{README}: results from {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
