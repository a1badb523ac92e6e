"""The `scenarionet` source: ScenarioNet databases (nuScenes, Waymo Open Motion, nuPlan, Argoverse 2, Lyft, ...
converted to MetaDrive's scenario description) -> Samples.

`data.root` is one database (a folder with `dataset_summary.pkl`, `dataset_mapping.pkl` and `sd_*.pkl` scenario
files; the mapping gives each file's folder relative to the database, as ScenarioNet's combined databases use)
or a folder of databases (each sub-folder holding a `dataset_summary.pkl`). A work unit is one scenario file.
Pickles can run code when loaded: they are read with data_prep.pickles' restricted unpickler, which builds
plain data only, and should come from trusted databases all the same (docs/security.md).

Scenario: `tracks` (per frame `position`, `heading`, `velocity`, `valid`, `length`, `width`, `height`, and a
`type`), `map_features` (data_prep.scenarionet_map), `dynamic_map_states` (traffic lights, data_prep.
scenarionet_lights: a sample's map.red_lights are the lanes red at its t0, PDM-Closed's stop lines), `metadata`
(`sdc_id`, `ts`, `dataset`, `map`, ...) on a 10 Hz timeline.
The ego is the SDC; one sample every `stride_s` where its track covers t0 - 1.5 s ... t0 + 4 s. Classes map to
NAVSIM's: VEHICLE, PEDESTRIAN, CYCLIST -> BICYCLE, TRAFFIC_CONE, TRAFFIC_BARRIER -> BARRIER, TRAFFIC_OBJECT and
OTHER -> GENERIC_OBJECT. Box sizes are each track's median over its valid frames.

Split: a scenario is "test" if its location (metadata `map`, `city` or `location`) is in `test_locations`, or if
its log (metadata `log_name`, `log_token`, `log_id`, else Waymo's `source_file`, else the scenario itself) falls
in the `test_fraction` share by hash, so scenarios cut from one log never straddle the splits.

What exports get wrong, corrected per scenario, each said in meta["fixes"] of its samples:
- the SDC's length and width swapped (nuScenes' ego is exported as 1.73 m long, 4.08 m wide): length < width is
  swapped back;
- the SDC's position at its rear axle rather than its box centre (datasets in `ego_at_rear_axle`): moved to the
  centre the builder expects, as a rigid body;
- an SDC track taken as every 5th message of a 50 Hz CAN pose stream (`retime_ego`): a dropped message makes that
  step 1 / can_hz longer, so the ego runs ahead of the annotated agents in time. A step's message count is its
  length over the median of the two steps either side, times 5 (a speed spike of 6/5 is one dropped message;
  under a steady acceleration the median is the step itself); the poses are re-timed with
  those durations and re-sampled on the scenario's clock, and the ego's velocity and acceleration are differenced
  from the re-timed poses. The poses past the clock's end (the time the dropped messages took) go unused.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from data_prep.builder import (
    FUTURE_FRAMES,
    HISTORY_FRAMES,
    GlobalScene,
    Track,
    build_sample,
    ego_params_from_box,
    rear_axle_states,
)
from data_prep.geometry import wrap_angle
from data_prep.pickles import load_pickle
from data_prep.scenarionet_lights import red_light_timelines
from data_prep.scenarionet_map import scenario_map
from data_prep.skips import SkipReport
from pipeline.config import Config, ScenarioNetConfig
from pipeline.errors import DataError
from pipeline.scene import AGENT_DT, EgoParams, Sample

SOURCE = "scenarionet"
SUMMARY, MAPPING = "dataset_summary.pkl", "dataset_mapping.pkl"
TYPE_MAP = {"VEHICLE": "VEHICLE", "PEDESTRIAN": "PEDESTRIAN", "CYCLIST": "BICYCLE", "TRAFFIC_CONE": "TRAFFIC_CONE",
            "TRAFFIC_BARRIER": "BARRIER", "TRAFFIC_OBJECT": "GENERIC_OBJECT", "OTHER": "GENERIC_OBJECT"}
LOCATION_KEYS = ("map", "city", "location")
LOG_KEYS = ("log_name", "log_token", "log_id", "source_file")
DEFAULT_HEIGHT_M = 1.5  # boxes exported without a height
MOVING_STEP_M = 0.05  # below this median step (0.5 m/s) the ego stands and no step is re-timed
TIME_TOLERANCE_S = 1e-3


@dataclass(frozen=True)
class ScenarioNetUnit:
    file: str  # the sd_*.pkl scenario file
    scenario: str  # the file name, the key of the summary and the mapping
    location: str
    log: str
    split: str  # "train" | "test"


def _hash_fraction(name: str) -> float:
    return int(hashlib.sha1(name.encode()).hexdigest()[:8], 16) / 2**32


def databases(root: Path) -> list[Path]:
    if (root / SUMMARY).is_file():
        return [root]
    found = sorted(p for p in root.iterdir() if p.is_dir() and (p / SUMMARY).is_file()) if root.is_dir() else []
    if not found:
        raise DataError(root, "data.root", f"a ScenarioNet database (a folder with {SUMMARY}) or a folder of them",
                        reason="no_input_files")
    return found


def work_units(cfg: Config) -> list[ScenarioNetUnit]:
    sn = cfg.data.scenarionet
    units = []
    for db in databases(Path(cfg.data.root)):
        summary = load_pickle(db / SUMMARY, "ScenarioNet dataset summary", "unreadable_summary")
        if not isinstance(summary, dict) or not all(isinstance(v, dict) for v in summary.values()):
            raise DataError(db / SUMMARY, "pickle", "a dict of scenario file name -> metadata dict",
                            reason="unreadable_summary")
        mapping = {}
        if (db / MAPPING).is_file():
            mapping = load_pickle(db / MAPPING, "ScenarioNet dataset mapping", "unreadable_mapping")
            if not isinstance(mapping, dict):
                raise DataError(db / MAPPING, "pickle", "a dict of scenario file name -> relative folder",
                                reason="unreadable_mapping")
        for name in sorted(summary):
            meta = summary[name]
            location = next((str(meta[k]) for k in LOCATION_KEYS if meta.get(k)), "")
            log = next((f"{k}:{meta[k]}" for k in LOG_KEYS if meta.get(k)), f"scenario:{name}")
            group = f"{meta.get('dataset', '')}|{log}"
            test = location in sn.test_locations or _hash_fraction(group) < sn.test_fraction
            units.append(ScenarioNetUnit(str(db / str(mapping.get(name, "")) / name), str(name), location, log,
                                         "test" if test else "train"))
    return units


def unit_samples(unit: ScenarioNetUnit, cfg: Config, report: SkipReport) -> Iterator[Sample]:
    """The SDC's samples of one scenario; meta["t0"] is seconds on the scenario's clock."""
    sn = cfg.data.scenarionet
    try:
        sc = read_scenario(unit.file, sn, unit.location)
    except DataError as err:
        report.handle(err)
        return
    valid = sc.scene.tracks[sc.ego].valid
    stride = round(sn.stride_s / AGENT_DT)
    starts = [t0 for t0 in range(HISTORY_FRAMES, len(valid) - FUTURE_FRAMES, stride)
              if valid[t0 - HISTORY_FRAMES : t0 + FUTURE_FRAMES + 1].all()]
    if not starts:
        report.skip("ego_track_too_short", f"{unit.file}: the SDC is not recorded over 5.5 s")
    for t0 in starts:
        sample = build_sample(sc.scene, sc.ego, t0, ego_params=sc.ego_params, render=cfg.data.render,
                              radius_m=sn.radius_m)
        if not len(sample.map.route):
            report.skip("no_route", f"{unit.file}: SDC at t0 step {t0} is not on the lane graph")
            continue
        sample.meta.update(file=Path(unit.file).name, dataset=sc.dataset, fixes=sc.fixes, split=unit.split)
        yield sample


@dataclass
class Scenario:
    """One scenario file, read and corrected."""

    scene: GlobalScene
    ego: int  # the SDC's track index
    ego_params: EgoParams
    dataset: str  # metadata["dataset"]
    fixes: list[str]  # what was corrected, inferred or defaulted, in words


def read_scenario(path: str | Path, sn: ScenarioNetConfig, location: str = "") -> Scenario:
    """One sd_*.pkl, validated (DataError naming the file and field) and corrected (module docstring)."""
    path = str(path)
    sd = load_pickle(path, "ScenarioNet scenario", "unreadable_scenario")
    if not isinstance(sd, dict):
        raise DataError(path, "pickle", "a scenario dict", reason="unreadable_scenario")
    for key, kind in (("tracks", dict), ("map_features", dict), ("metadata", dict)):
        if not isinstance(sd.get(key), kind):
            raise DataError(path, key, f"a {kind.__name__}", reason="bad_scenario")
    meta = sd["metadata"]
    dataset = str(meta.get("dataset", ""))
    total = _timeline(path, meta)
    sdc = str(meta.get("sdc_id"))
    if sdc not in {str(k) for k in sd["tracks"]}:
        raise DataError(path, "metadata.sdc_id", "the id of a track in tracks", reason="bad_scenario")
    tracks, fixes = [], []
    ego = -1
    for tid, raw in sd["tracks"].items():
        track = _track(path, str(tid), raw, total)
        if str(tid) == sdc:
            ego = len(tracks)
            track, fixes = _fix_ego(track, dataset, sn)
        tracks.append(track)
    map_data, notes = scenario_map(path, sd["map_features"], dataset, sn)
    red_lights, light_notes = red_light_timelines(path, sd.get("dynamic_map_states"),
                                                  {ln.id for ln in map_data.lanes}, total)
    scene = GlobalScene(source=SOURCE, log=str(sd.get("id", meta.get("scenario_id", Path(path).stem))),
                        tracks=tracks, map=map_data, dt=AGENT_DT, location=location, red_lights=red_lights)
    params = ego_params_from_box(tracks[ego].length, tracks[ego].width, tracks[ego].height)
    return Scenario(scene, ego, params, dataset, fixes + notes.lines() + light_notes)


def _timeline(path: str, meta: dict) -> int:
    ts = np.asarray(meta.get("ts", []), np.float64).reshape(-1)
    if len(ts) < 2 or not np.isfinite(ts).all() or np.abs(np.diff(ts) - AGENT_DT).max() > TIME_TOLERANCE_S:
        raise DataError(path, "metadata.ts", f"time stamps {AGENT_DT} s apart (the pipeline's 10 Hz timeline)",
                        reason="unsupported_time_step")
    return len(ts)


def _array(path: str, where: str, value, total: int, width: int | None) -> np.ndarray:
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is not None and width is None and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    ok = arr is not None and len(arr) == total and (arr.ndim == 1 if width is None else
                                                    arr.ndim == 2 and arr.shape[1] >= width)
    if not ok:
        shape = f"({total},)" if width is None else f"({total}, {width} or more)"
        raise DataError(path, where, f"an array of shape {shape}", reason="bad_track")
    return arr if width is None else arr[:, :width]


def _track(path: str, tid: str, raw, total: int) -> Track:
    where = f"tracks[{tid}]"
    if not isinstance(raw, dict) or not isinstance(raw.get("state"), dict):
        raise DataError(path, f"{where}.state", "a track dict with a state dict", reason="bad_track")
    kind = raw.get("type")
    if kind not in TYPE_MAP:
        raise DataError(path, f"{where}.type", f"one of {sorted(TYPE_MAP)}, got {kind!r}", reason="bad_track")
    st = raw["state"]
    for key in ("position", "heading", "valid", "length", "width"):
        if key not in st:
            raise DataError(path, f"{where}.state.{key}", "a per-frame array", reason="bad_track")
    valid = _array(path, f"{where}.state.valid", st["valid"], total, None) > 0.5
    xy = _array(path, f"{where}.state.position", st["position"], total, 2)
    heading = _array(path, f"{where}.state.heading", st["heading"], total, None)
    velocity = (_array(path, f"{where}.state.velocity", st["velocity"], total, 2) if "velocity" in st
                else _segment_gradient(xy, valid))
    for key, arr in (("position", xy), ("heading", heading), ("velocity", velocity)):
        v = arr[valid]
        if not np.isfinite(v).all() or (v.size and np.abs(v).max() > np.finfo(np.float32).max):
            raise DataError(path, f"{where}.state.{key}", "finite values that float32 can hold in valid frames",
                            reason="bad_track")
    size = []
    for key in ("length", "width", "height"):
        if key not in st:
            size.append(DEFAULT_HEIGHT_M)
            continue
        v = _array(path, f"{where}.state.{key}", st[key], total, None)[valid]
        value = float(np.median(v)) if len(v) else 0.0
        if not np.isfinite(value) or value <= 0:
            raise DataError(path, f"{where}.state.{key}", "a positive box size in valid frames", reason="zero_size_box")
        size.append(value)
    states = np.zeros((total, 7))
    states[:, 0:2], states[:, 2], states[:, 3:5] = xy, heading, velocity
    states[:, 5:7] = _segment_gradient(velocity, valid)
    states[~valid] = 0.0
    return Track(token=tid, type=TYPE_MAP[kind], length=size[0], width=size[1], height=size[2], states=states,
                 valid=valid)


def _segments(valid: np.ndarray) -> list[np.ndarray]:
    """Index runs of consecutive valid frames."""
    idx = np.flatnonzero(valid)
    return [s for s in np.split(idx, np.flatnonzero(np.diff(idx) != 1) + 1) if len(s)] if len(idx) else []


def _segment_gradient(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    out = np.zeros_like(values)
    for seg in _segments(valid):
        if len(seg) > 1:
            out[seg] = np.gradient(values[seg], AGENT_DT, axis=0)
    return out


def _fix_ego(track: Track, dataset: str, sn: ScenarioNetConfig) -> tuple[Track, list[str]]:
    fixes = []
    if track.length < track.width:
        fixes.append(f"ego length/width swapped: {track.length:.2f} x {track.width:.2f} m read as "
                     f"{track.width:.2f} x {track.length:.2f} m")
        track = replace(track, length=track.width, width=track.length)
    if dataset in sn.retime_ego:
        track, dropped = retime_track(track, sn.can_hz)
        if dropped:
            fixes.append(f"ego re-timed from its poses: {dropped} dropped CAN messages "
                         f"({dropped / sn.can_hz:.2f} s)")
    if dataset in sn.ego_at_rear_axle:
        d = ego_params_from_box(track.length, track.width).rear_axle_to_center
        states = track.states.copy()
        for seg in _segments(track.valid):
            states[seg] = rear_axle_states(track.states[seg], -d, AGENT_DT)  # rear axle -> centre: the inverse
        track = replace(track, states=states)
        fixes.append(f"ego position moved from the rear axle to the box centre ({d:.2f} m ahead)")
    return track, fixes


def retime_track(track: Track, can_hz: float) -> tuple[Track, int]:
    """The track's first valid run re-timed for dropped CAN messages (module docstring) and the number dropped;
    the track as it was when none are."""
    seg = _segments(track.valid)[0] if track.valid.any() else np.zeros(0, int)
    if len(seg) < 3:
        return track, 0
    xy = track.states[seg, 0:2]
    step = np.hypot(*np.diff(xy, axis=0).T)
    around = np.lib.stride_tricks.sliding_window_view(np.pad(step, 2, mode="edge"), 5)[:, [0, 1, 3, 4]]
    median = np.median(around, axis=1)  # = the step itself where speed changes linearly; a lone spike is ignored
    per_step = round(can_hz * AGENT_DT)
    ratio = np.where(median > MOVING_STEP_M, step / np.maximum(median, 1e-9), 1.0)
    messages = np.maximum(per_step, np.round(per_step * ratio)).astype(int)
    dropped = int((messages - per_step).sum())
    if not dropped:
        return track, 0
    times = np.concatenate([[0.0], np.cumsum(messages / can_hz)])  # >= the clock's: every grid time is covered
    grid = np.arange(len(seg)) * AGENT_DT
    states = track.states.copy()
    states[seg, 0] = np.interp(grid, times, xy[:, 0])
    states[seg, 1] = np.interp(grid, times, xy[:, 1])
    states[seg, 2] = wrap_angle(np.interp(grid, times, np.unwrap(track.states[seg, 2])))
    states[seg, 3:5] = np.gradient(states[seg, 0:2], AGENT_DT, axis=0)
    states[seg, 5:7] = np.gradient(states[seg, 3:5], AGENT_DT, axis=0)
    return replace(track, states=states), dropped
