"""The `commonroad` source: CommonRoad scenario XML (e.g. the NGSIM set) -> Samples.

Work unit = one distinct traffic window. Files that differ only in their planning problem carry the same
traffic; they are grouped by a hash of every obstacle's id and initial state and read once (the first file
by name names the window). Split: a window is "test" if its location (the benchmark id up to the first "-",
e.g. USA_US101) starts with one of `test_locations`, or if it falls in the deterministic
`test_window_fraction` share of its location's windows in the folder (ranked by a hash of the window id);
never by sample.
`data.max_files` caps the number of windows (one file is read per window), taken round-robin over
locations so that a small run still sees every location.

Tracks: NGSIM positions are noisy. Each recorded segment's positions are smoothed with a Savitzky-Golay
filter (`smoothing_window` steps of 0.1 s, `smoothing_order`); velocity and acceleration are the same
filter's derivatives over the wider `derivative_window` (at 9 steps p99 |a| is ~6 m/s^2 and 7 % of the 5.5 s
ego windows exceed 8 m/s^2 somewhere; at 21 steps 3.2 m/s^2 and 0.3 %). Heading is the recorded orientation
(unwrapped) smoothed over `derivative_window`: above 3 m/s it agrees with the smoothed velocity's direction
(p99 0.065 rad), and unlike that direction it stays defined when a vehicle stands or creeps in a queue,
where the direction of noisy positions swings by up to pi. Static obstacles are boxes present over the
whole window.

Ego candidates: every vehicle (car, truck, ...) recorded without a gap for at least `min_track_s`; one sample
every `stride_s` on the window's timeline wherever its track covers t0 - 1.5 s ... t0 + 4 s. Ego geometry:
data_prep.builder.ego_params_from_box (its box; axle distances scaled from the Pacifica). CommonRoad boxes
have no height: BOX_HEIGHT_M is assumed per type.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

from data_prep.builder import FUTURE_FRAMES, HISTORY_FRAMES, GlobalScene, Track, build_sample
from data_prep.commonroad_xml import OBSTACLE_TYPE_MAP, VEHICLE_TYPES, XmlObstacle, XmlScenario, read_scenario, \
    traffic_signature
from data_prep.errors import DataError, SkipReport
from data_prep.geometry import wrap_angle
from data_prep.lanelets import lanelet_map
from pipeline.config import CommonRoadConfig, Config
from pipeline.scene import AGENT_DT, Sample

SOURCE = "commonroad"
BOX_HEIGHT_M = {"car": 1.777, "taxi": 1.777, "priorityVehicle": 1.777, "parkedVehicle": 1.777,
                "truck": 3.5, "bus": 3.2, "motorcycle": 1.5, "bicycle": 1.7, "pedestrian": 1.75}
DEFAULT_BOX_HEIGHT_M = 1.0


@dataclass(frozen=True)
class CommonRoadUnit:
    window: str  # traffic window id: the stem of the first file (by name) that carries it
    files: tuple[str, ...]  # every file with this traffic; the first is read
    location: str
    split: str  # "train" | "test"


def location_of(stem: str) -> str:
    """USA_US101-10_1_T-1 -> USA_US101 (CommonRoad ids: COUNTRY_SCENE-CONFIG_...)."""
    return stem.split("-", 1)[0]


def work_units(cfg: Config) -> list[CommonRoadUnit]:
    root = Path(cfg.data.root)
    files = sorted(root.glob("*.xml"))
    if not files:
        raise DataError(root, "data.root", "a folder with CommonRoad *.xml files", reason="no_input_files")
    windows: dict[str, list[Path]] = defaultdict(list)
    for f in files:
        try:
            key = traffic_signature(f)
        except DataError:
            key = f"unreadable:{f.name}"  # its own unit: unit_samples reports the error under data.on_error
        windows[key].append(f)
    by_location: dict[str, list[tuple[str, ...]]] = defaultdict(list)
    for group in windows.values():
        by_location[location_of(group[0].stem)].append(tuple(str(f) for f in group))
    cr = cfg.data.commonroad
    per_location = []
    for location in sorted(by_location):
        groups = sorted(by_location[location])
        test = _test_windows([Path(g[0]).stem for g in groups], location, cr)
        per_location.append([CommonRoadUnit(Path(g[0]).stem, g, location, "test" if Path(g[0]).stem in test else "train")
                             for g in groups])
    units = [loc[rank] for rank in range(max(map(len, per_location))) for loc in per_location if rank < len(loc)]
    return units[: cfg.data.max_files] if cfg.data.max_files > 0 else units


def _test_windows(windows: list[str], location: str, cr: CommonRoadConfig) -> set[str]:
    if any(location.startswith(p) for p in cr.test_locations):
        return set(windows)
    ranked = sorted(windows, key=lambda w: hashlib.sha1(w.encode()).hexdigest())
    return set(ranked[: round(cr.test_window_fraction * len(windows))])


def unit_samples(unit: CommonRoadUnit, cfg: Config, report: SkipReport) -> Iterator[Sample]:
    cr = cfg.data.commonroad
    try:
        scn = read_scenario(unit.files[0])
        scene = scene_from_scenario(scn, cr, unit.window, unit.location)
    except DataError as err:
        report.handle(err)
        return
    stride = round(cr.stride_s / scene.dt)
    for ego in ego_candidates(scn, scene, cr, report):
        valid = scene.tracks[ego].valid
        for t0 in range(0, len(valid), stride):
            lo, hi = t0 - HISTORY_FRAMES, t0 + FUTURE_FRAMES
            if lo < 0 or hi >= len(valid) or not valid[lo : hi + 1].all():
                continue
            sample = build_sample(scene, ego, t0, render=cfg.data.render, radius_m=cr.radius_m)
            if not len(sample.map.route):
                report.skip("no_route", f"{unit.window}: ego {scene.tracks[ego].token} at t0 step {t0} "
                                        "is not on the lane graph")
                continue
            sample.meta["split"] = unit.split
            yield sample


def ego_candidates(scn: XmlScenario, scene: GlobalScene, cr: CommonRoadConfig, report: SkipReport) -> list[int]:
    """Dynamic vehicles with a gap-free record of at least min_track_s (shorter ones are counted as skipped,
    one count per vehicle)."""
    need = round(cr.min_track_s / scene.dt)
    out = []
    for i, (obstacle, track) in enumerate(zip(scn.obstacles, scene.tracks)):
        if obstacle.static or obstacle.type not in VEHICLE_TYPES:
            continue
        if _longest_run(track.valid) - 1 >= need:
            out.append(i)
        else:
            report.skip("ego_track_too_short")
    return out


def scene_from_scenario(scn: XmlScenario, cr: CommonRoadConfig, window: str, location: str) -> GlobalScene:
    if abs(scn.dt - AGENT_DT) > 1e-9:
        raise DataError(scn.path, "commonRoad@timeStepSize", f"{AGENT_DT} s (the pipeline's 10 Hz timeline), "
                                                             f"got {scn.dt}", reason="unsupported_time_step")
    dynamic = [o for o in scn.obstacles if not o.static]
    total = max([int(o.steps[-1]) + 1 for o in dynamic] + [1])
    tracks = [_track(o, total, cr) for o in scn.obstacles]
    return GlobalScene(source=SOURCE, log=window, tracks=tracks, map=lanelet_map(scn), dt=scn.dt, location=location)


def _track(o: XmlObstacle, total: int, cr: CommonRoadConfig) -> Track:
    states = np.zeros((total, 7))
    valid = np.zeros(total, bool)
    if o.static:
        states[:, 0:2] = o.xy[0]
        states[:, 2] = o.orientation[0]
        valid[:] = True
    else:
        keep = o.steps < total
        steps, xy, ori = o.steps[keep], o.xy[keep], o.orientation[keep]
        breaks = np.flatnonzero(np.diff(steps) != 1) + 1
        for seg in np.split(np.arange(len(steps)), breaks):
            states[steps[seg]] = smooth_segment(xy[seg], ori[seg], AGENT_DT, cr.smoothing_window,
                                                     cr.derivative_window, cr.smoothing_order)
            valid[steps[seg]] = True
    return Track(
        token=f"static:{o.id}" if o.static else o.id,
        type=OBSTACLE_TYPE_MAP.get(o.type, "GENERIC_OBJECT"),
        length=o.length,
        width=o.width,
        height=BOX_HEIGHT_M.get(o.type, DEFAULT_BOX_HEIGHT_M),
        states=states,
        valid=valid,
    )


def smooth_segment(xy: np.ndarray, orientation: np.ndarray, dt: float, window: int, derivative_window: int,
                   order: int) -> np.ndarray:
    """(N, 2) positions of consecutive steps -> (N, 7) x, y, heading, vx, vy, ax, ay (global frame).
    Positions: Savitzky-Golay over `window` steps; velocity and acceleration: its derivatives over the
    wider `derivative_window`; heading: the recorded orientation (unwrapped) smoothed over the same wider
    window. Windows shrink to the segment's length; below order + 1 steps, raw values and finite differences."""
    n = len(xy)
    out = np.zeros((n, 7))
    out[:, 0:2] = _savgol(xy, window, order, 0, dt)
    out[:, 3:5] = _savgol(xy, derivative_window, order, 1, dt)
    out[:, 5:7] = _savgol(xy, derivative_window, order, 2, dt)
    out[:, 2] = wrap_angle(_savgol(np.unwrap(orientation), derivative_window, order, 0, dt))
    return out


def _savgol(xy: np.ndarray, window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    n = len(xy)
    w = min(window, n if n % 2 else n - 1)
    if w > order:
        return savgol_filter(xy, w, order, deriv=deriv, delta=dt, axis=0, mode="interp")
    out = np.asarray(xy, np.float64)
    for _ in range(deriv):
        out = np.gradient(out, dt, axis=0) if n > 1 else np.zeros_like(out)
    return out


def _longest_run(valid: np.ndarray) -> int:
    best = run = 0
    for v in valid:
        run = run + 1 if v else 0
        best = max(best, run)
    return best

