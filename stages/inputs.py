"""Stage `inputs`: the fingerprint of the input files of `data.root` (data_prep.inputs) in data/inputs.json.

    python -m stages.inputs [recipe.yaml ...] [key=value ...]

DVC runs it on every `dvc repro` (always_changed) and `prepare` depends on its output, so prepare reruns when
files are added to, removed from or changed in data.root, and only then: the same files write the same bytes.
"""

from __future__ import annotations

import sys

from data_prep.inputs import input_fingerprint
from pipeline.io import atomic_write_json
from stages.common import exit_on, parse_args

OUT = "data/inputs.json"  # dvc.yaml's `inputs` output and a `prepare` dependency


def main(argv: list[str] | None = None) -> None:
    cfg = parse_args(sys.argv[1:] if argv is None else argv)
    with exit_on():
        fingerprint = input_fingerprint(cfg.data)
    atomic_write_json(OUT, fingerprint)
    print(f"{OUT}: " + ("; ".join(f"data.{k}: {v['files']} files, {v['bytes']} bytes" for k, v in fingerprint.items())
                        or "no input folders"))


if __name__ == "__main__":
    main()
