"""The fingerprint of prepare's input files: what makes a prepared folder stale when files are added to, removed
from or changed in `data.root` (and `data.navsim_maps_root`, NAVSIM's maps, which may lie outside it).

A folder's fingerprint is its file count, total size and the sha256 of its sorted list of (path relative to the
folder, size, mtime_ns). The list is stat'ed, not the files read: NAVSIM's sensor blobs are far too large to hash
on every `dvc repro`, while an added, removed, grown or rewritten file changes a line of the list. A copy or a
`touch` changes the mtime and so the fingerprint although no byte changed; that costs a prepare that writes the
same shards, whose hash then spares the stages after it. The manifest records the fingerprint rather than the
list itself, which for NAVSIM holds a line per camera image. Hidden files and folders (names starting with ".")
are left out, as the sources' globs leave them out, and so are dangling links; symbolic links are followed (a
dataset is often a tree of links), each real folder once.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from pipeline.config import DataConfig
from pipeline.errors import ConfigError

INPUT_FOLDERS = ("root", "navsim_maps_root")  # DataConfig fields that name folders of input files


def input_fingerprint(data: DataConfig) -> dict[str, dict]:
    """{field: folder_fingerprint} of every input folder that `data` sets ({} for highway-env, which reads none).
    ConfigError naming the setting when one is not a folder."""
    out = {}
    for key in INPUT_FOLDERS:
        if folder := getattr(data, key):
            if not Path(folder).is_dir():
                raise ConfigError(f"data.{key}: expected a folder of input files, got '{folder}' (no such folder)")
            out[key] = folder_fingerprint(Path(folder))
    return out


def folder_fingerprint(root: Path) -> dict:
    """{"files": count, "bytes": total size, "sha256": digest of the sorted (relative path, size, mtime_ns) lines}."""
    lines = sorted(_file_lines(root))
    digest = hashlib.sha256("".join(f"{path}\0{size}\0{mtime}\n" for path, size, mtime in lines).encode())
    return {"files": len(lines), "bytes": sum(size for _, size, _ in lines), "sha256": digest.hexdigest()}


def _file_lines(root: Path) -> list[tuple[str, int, int]]:
    lines, seen = [], set()
    for folder, dirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:  # a link back up the tree, or a second link to one folder
            dirs.clear()
            continue
        seen.add(real)
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))  # sorted: the same path wins for a linked folder
        for name in files:
            path = Path(folder, name)
            if name.startswith(".") or not path.exists():  # hidden, or a dangling link: not an input
                continue
            st = path.stat()
            lines.append((path.relative_to(root).as_posix(), st.st_size, st.st_mtime_ns))
    return lines
