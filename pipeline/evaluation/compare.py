"""Two evaluations of the same test scenes, paired scene by scene: run B minus run A for each planner row, with a
cluster-bootstrap interval over egos (pipeline.evaluation.bootstrap).

    a, b = read_scenes("outputs/evaluate_sft"), read_scenes("outputs/evaluate_rl")   # their scenes.csv
    result = compare(a, b, resamples=2000)      # method -> Interval of B - A, x1 (fractions as scored)

Means of two runs side by side cannot say whether a gain of a point is real: both runs share their hard scenes,
so the paired difference is far less noisy than either mean, and one ego's frames must be resampled together.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.config import FRAME_KINDS
from pipeline.evaluation.baselines import BASELINES, METRICS
from pipeline.evaluation.bootstrap import ClusterBootstrap, Interval

SCENES = "scenes.csv"  # the per-scene file the evaluate stage writes into eval.out (pipeline.evaluation.report)
NUMERIC_EXTRAS = ("goals_valid", "autoedit_tokens", "copy_visible")  # its per-scene counts besides the scores


@dataclass(frozen=True)
class SceneScores:
    path: Path
    keys: list[str]
    groups: list[str]
    columns: dict[str, np.ndarray]  # "<method>.<metric>" -> (scenes,) values
    frames: list[str]  # each scene's frame kind under the run's decode.schedule ("full" where the file has none)
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # other numeric columns (autoedit_tokens, ...)

    @property
    def methods(self) -> list[str]:
        """Every method with a PDMS column, in the file's order."""
        return [c[: -len(".pdms")] for c in self.columns if c.endswith(".pdms")]


def read_scenes(path: str | Path) -> SceneScores:
    """An evaluation's scenes.csv (or the eval.out folder holding it)."""
    path = Path(path)
    if path.is_dir():
        path = path / SCENES
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no per-scene scores; `python -m stages.evaluate` writes them to "
                                f"eval.out/{SCENES}")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header = list(reader.fieldnames or [])
        rows = list(reader)
    missing = [c for c in ("key", "group") if c not in header]
    if missing or not any(c.endswith(".pdms") for c in header):
        raise ValueError(f"{path}: expected the columns key, group and at least one <method>.pdms, got {header}")
    if not rows:
        raise ValueError(f"{path}: no scenes")
    keys = [r["key"] for r in rows]
    if len(set(keys)) != len(keys):
        raise ValueError(f"{path}: column key: expected each scene once, "
                         f"{len(keys) - len(set(keys))} keys repeat")
    scored = [c for c in header if c.rsplit(".", 1)[-1] in METRICS]
    columns = {}
    for c in scored:
        values = []
        for line, r in enumerate(rows, start=2):
            try:
                v = float(r[c])
            except (TypeError, ValueError):
                v = math.nan
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{path}: line {line}, column {c}: expected a score in [0, 1], got {r[c]!r}")
            values.append(v)
        columns[c] = np.asarray(values)
    extra = {c: _numbers(path, rows, c) for c in NUMERIC_EXTRAS if c in header}
    return SceneScores(path, keys, [r["group"] for r in rows], columns, [r.get("frame") or "full" for r in rows],
                       extra)


def _numbers(path: Path, rows: list[dict], column: str) -> np.ndarray:
    values = []
    for line, r in enumerate(rows, start=2):
        try:
            values.append(float(r[column]))
        except (TypeError, ValueError):
            raise ValueError(f"{path}: line {line}, column {column}: expected a number, got {r[column]!r}") from None
    return np.asarray(values)


def aligned(a: SceneScores, b: SceneScores) -> np.ndarray:
    """Index into b's scenes in a's order, after checking both evaluated the same scenes in the same clusters."""
    where = {k: i for i, k in enumerate(b.keys)}
    only_a = [k for k in a.keys if k not in where]
    only_b = len(b.keys) - (len(a.keys) - len(only_a))
    if only_a or only_b:
        raise ValueError(f"{a.path} and {b.path}: expected the same test scenes, {len(only_a)} are only in the "
                         f"first and {only_b} only in the second (same data.out, eval.stride and "
                         "eval.max_samples?)")
    index = np.asarray([where[k] for k in a.keys])
    for key, group, i in zip(a.keys, a.groups, index):
        if b.groups[i] != group:
            raise ValueError(f"{a.path} and {b.path}: scene {key} is in cluster {group!r} in the first and "
                             f"{b.groups[i]!r} in the second")
    return index


def _subset(run: SceneScores, rows: np.ndarray) -> SceneScores:
    return SceneScores(run.path, [run.keys[i] for i in rows], [run.groups[i] for i in rows],
                       {c: v[rows] for c, v in run.columns.items()}, [run.frames[i] for i in rows],
                       {c: v[rows] for c, v in run.extra.items()})


def restrict_frames(a: SceneScores, b: SceneScores, frames: str) -> tuple[SceneScores, SceneScores]:
    """Both runs on the scenes that run B planned as `frames` frames ("all": every scene): `lite` sets an asd
    run's lite frames against the same frames of a draft_edit run."""
    if frames == "all":
        return a, b
    if frames not in FRAME_KINDS:
        raise ValueError(f"frames: expected all or one of {FRAME_KINDS}, got {frames!r}")
    index = aligned(a, b)
    kept = np.flatnonzero([b.frames[i] == frames for i in index])
    if not len(kept):
        raise ValueError(f"{b.path}: no {frames} frames to compare on")
    return _subset(a, kept), _subset(b, index[kept])


def compare(a: SceneScores, b: SceneScores, resamples: int = 2000, seed: int = 0, metric: str = "pdms"
            ) -> dict[str, Interval]:
    """method -> the mean over scenes of B's `metric` minus A's and its 95% interval, for every planner row
    both runs have (the baselines are the same in both runs; see baselines_agree)."""
    if metric not in METRICS:
        raise ValueError(f"metric: expected one of {METRICS}, got {metric!r}")
    index = aligned(a, b)
    methods = [m for m in a.methods if m in b.methods and m not in BASELINES]
    if not methods:
        raise ValueError(f"{a.path} and {b.path}: no planner row in common (first: {a.methods}, "
                         f"second: {b.methods})")
    bootstrap = ClusterBootstrap(a.groups, resamples, seed)
    return {m: bootstrap.mean(b.columns[f"{m}.{metric}"][index] - a.columns[f"{m}.{metric}"]) for m in methods}


def baselines_agree(a: SceneScores, b: SceneScores, tolerance: float = 1e-9) -> bool:
    """Whether the two runs scored the baselines alike on every scene: if not, they ran different scorer
    settings and their planner rows are not judged by the same rules."""
    index = aligned(a, b)
    shared = [c for c in a.columns if c.split(".", 1)[0] in BASELINES and c in b.columns]
    return all(np.allclose(a.columns[c], b.columns[c][index], rtol=0.0, atol=tolerance) for c in shared)
