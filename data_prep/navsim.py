"""The `navsim` source: NAVSIM / OpenScene logs, their camera JPEGs and the nuPlan maps -> Samples.

`data.root` is a NAVSIM workspace `dataset/` folder: `navsim_logs/<split>/<log>.pkl`,
`sensor_blobs/<split>/<log>/CAM_*/*.jpg` and `maps/` (or `data.navsim_maps_root`). A work unit is one log.
Scenes are NAVSIM's SceneFilter windows (data_prep.navsim_logs); each becomes one Sample (data_prep.navsim_scene).

Train/test: `data.navsim_split` names one or more OpenScene split folders. With several ("trainval,test"), a
log's split is its folder's own: "test" -> test, any other -> train. With one, logs are assigned by a hash of
the log name (`data.navsim_test_fraction` of them to test). NAVSIM's navtrain / navtest are token lists (scene
filters) over the trainval / test folders; they are not applied here, every scene passing the SceneFilter is
kept, and each Sample carries its scene token in meta["token"] for filtering downstream.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from data_prep.navsim_logs import CURRENT, WINDOW, Frame, load_log, parse_frame, scene_windows
from data_prep.navsim_scene import build_sample
from data_prep.nuplan_map import LOCATION_ALIASES, load_map, map_file
from data_prep.skips import SkipReport
from pipeline.config import Config
from pipeline.errors import DataError
from pipeline.scene import Sample

SOURCE = "navsim"
TEST_SPLIT_FOLDERS = frozenset({"test"})


@dataclass(frozen=True)
class NavsimUnit:
    log: str  # navsim_logs/<split>/<log>.pkl
    blobs: str  # sensor_blobs/<split>
    maps_root: str
    split_folder: str
    split: str  # "train" | "test"


def _hash_fraction(name: str) -> float:
    return int(hashlib.sha1(name.encode()).hexdigest()[:8], 16) / 2**32


def work_units(cfg: Config) -> list[NavsimUnit]:
    data = cfg.data
    root = Path(data.root)
    splits = [s.strip() for s in data.navsim_split.split(",") if s.strip()]
    if not data.root or not splits:
        raise DataError(root, "data.root / data.navsim_split", "a NAVSIM workspace (navsim_logs/<split>/, "
                        "sensor_blobs/<split>/, maps/) and at least one split folder name")
    maps_root = data.navsim_maps_root or str(root / "maps")
    units = []
    for folder in splits:
        logs = root / "navsim_logs" / folder
        if not logs.is_dir():
            raise DataError(logs, "data.navsim_split", f"a folder of log pickles navsim_logs/{folder} under data.root")
        for pkl in sorted(logs.glob("*.pkl")):
            if len(splits) > 1:
                split = "test" if folder in TEST_SPLIT_FOLDERS else "train"
            else:
                split = "test" if _hash_fraction(pkl.stem) < data.navsim_test_fraction else "train"
            units.append(NavsimUnit(str(pkl), str(root / "sensor_blobs" / folder), maps_root, folder, split))
    return units


def _frames(log: str, raw_frames: list[dict], report: SkipReport) -> list[Frame | None]:
    """Each frame validated once; a malformed one is reported and left as None (its windows are dropped)."""
    frames: list[Frame | None] = []
    for i, raw in enumerate(raw_frames):
        try:
            frames.append(parse_frame(log, i, raw))
        except DataError as err:
            report.handle(err)
            frames.append(None)
    return frames


def unit_samples(unit: NavsimUnit, cfg: Config, report: SkipReport) -> Iterator[Sample]:
    """The Samples of one log. meta["t0"] is seconds since the log's first valid key frame."""
    try:
        raw_frames = load_log(unit.log)
    except DataError as err:
        report.handle(err)
        return
    frames = _frames(unit.log, raw_frames, report)
    starts, no_route, malformed = scene_windows(frames)
    for _ in range(no_route):
        report.skip("navsim: no route at the current frame")
    for _ in range(malformed):
        report.skip("navsim: window contains a malformed frame")
    if not starts:
        return
    first = next(f for f in frames if f is not None)
    try:
        nmap = load_map(map_file(unit.maps_root, first.map_location))
    except DataError as err:
        report.handle(err)
        return
    log = Path(unit.log)
    for start in starts:
        window = frames[start:start + WINDOW]
        current = window[CURRENT]
        meta = {
            "source": SOURCE,
            "log": current.log_name,
            "ego_id": "ego",
            "t0": (current.timestamp_us - first.timestamp_us) / 1e6,
            "split": unit.split,
            "location": LOCATION_ALIASES.get(current.map_location, current.map_location),
            "navsim_split": unit.split_folder,
        }
        try:
            sample = build_sample(window, nmap, log=log, blobs=Path(unit.blobs), render=cfg.data.render, meta=meta)
        except DataError as err:
            report.handle(err)
            continue
        yield sample
