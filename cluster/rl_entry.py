"""Entry point of the RL stage on a Ray cluster: `pipeline.rl.train.main(argv)` with `key=value` overrides.

Two ways in (cluster/README.md):
- `ray submit cluster/rl.yaml cluster/rl_entry.py -- rl.steps=30` copies this file alone to ~/rl_entry.py on the
  head and runs it with the login shell's `python`. The project is then the checkout that rl.yaml's file_mounts
  put at ~/reflectdrive2 (or $REFLECTDRIVE_HOME), and its .venv, when the running interpreter is another one.
- `ray job submit ... -- python -m cluster.rl_entry rl.steps=30` runs it inside a checkout.
Either way it runs from the project root, so relative paths (outputs/, params.yaml) mean what they do in `dvc repro`.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def project_root() -> Path:
    here = Path(__file__).resolve().parent.parent
    if (here / "pipeline").is_dir():
        return here
    return Path(os.environ.get("REFLECTDRIVE_HOME", "~/reflectdrive2")).expanduser().resolve()


def _reexec_in_project_venv(root: Path) -> None:
    """Replace this process by the project venv's python when that venv exists and is not the one running.

    Compares sys.prefix: a venv's python is a symlink to the base interpreter, so executable paths do not tell.
    """
    venv = root / ".venv"
    python = venv / "bin" / "python"
    if python.exists() and Path(sys.prefix).resolve() != venv.resolve():
        os.execv(str(python), [str(python), str(Path(__file__).resolve()), *sys.argv[1:]])


def main(argv: list[str]) -> int | None:
    root = project_root()
    if not (root / "pipeline").is_dir():
        raise SystemExit(f"rl_entry: no project at {root} (set REFLECTDRIVE_HOME to the checkout on this node)")
    _reexec_in_project_venv(root)
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    os.chdir(root)
    from stages.rl import main as train_main

    return train_main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
