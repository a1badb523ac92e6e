"""The `commonroad` source: CommonRoad scenario XML (e.g. the NGSIM set) -> Samples.

Work unit = one traffic window: the files that record the same traffic at overlapping times, found by
data_prep.commonroad_windows (the same vehicles on the same, re-centred map, with shifted clocks; files with
exactly the same traffic are read once). The first file by name names the window. Each vehicle-moment of a
window is sampled once (duplicates across its files are counted as skipped "duplicate_sample"), with t0 on the
window's clock. Split: a window is "test" if its location (the benchmark id up to the first "-", e.g.
USA_US101) starts with one of `test_locations`, or if it falls in the deterministic `test_window_fraction`
share of its location's windows in the folder (ranked by a hash of the window id); never by sample, so no
vehicle-moment is in both splits.
`data.max_files` caps the number of windows, taken round-robin over locations so that a small run still sees
every location.

Tracks: NGSIM positions are noisy. Each recorded segment's positions are smoothed with a Savitzky-Golay
filter (`smoothing_window` steps of 0.1 s, `smoothing_order`); velocity and acceleration are the same
filter's derivatives over the wider `derivative_window` (the narrow one leaves implausible accelerations in the
ego windows: docs/data.md). Heading: rear_axle_heading, the heading of a car whose rear axle does not slip along
the smoothed path, from the recorded orientation (smoothed over `derivative_window`) at the segment's first step.
The recorded orientation itself swings while a car stands in a queue and lags through slow turns (docs/data.md),
which would bend the rear-axle path the builder derives from it. Static obstacles are boxes present over the
whole window.

Ego candidates: every vehicle (car, truck, ...) recorded without a gap for at least `min_track_s`; one sample
every `stride_s` on the window's clock wherever its track covers t0 - 1.5 s ... t0 + 4 s. Dropped by design:
samples whose logged ego box reaches a dead end of the lanelet network within the 4 s (the recording goes on
where the map stops: "ego_runs_off_the_map"), and those whose route finds no lane ("no_route"). Ego geometry:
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

from data_prep.builder import (
    FUTURE_FRAMES,
    HISTORY_FRAMES,
    GlobalScene,
    Track,
    box_corners,
    build_sample,
    ego_params_from_box,
)
from data_prep.commonroad_windows import WindowFile, traffic_windows
from data_prep.commonroad_xml import (
    OBSTACLE_TYPE_MAP,
    VEHICLE_TYPES,
    XmlObstacle,
    XmlScenario,
    XmlTraffic,
    read_scenario,
    read_traffic,
)
from data_prep.geometry import wrap_angle
from data_prep.lanelets import MapExtent, lanelet_map, map_extent
from data_prep.skips import SkipReport
from pipeline.config import CommonRoadConfig, Config
from pipeline.errors import DataError
from pipeline.scene import AGENT_DT, Sample

SOURCE = "commonroad"
BOX_HEIGHT_M = {"car": 1.777, "taxi": 1.777, "priorityVehicle": 1.777, "parkedVehicle": 1.777,
                "truck": 3.5, "bus": 3.2, "motorcycle": 1.5, "bicycle": 1.7, "pedestrian": 1.75}
DEFAULT_BOX_HEIGHT_M = 1.0
HEADING_SPEED_FLOOR_MPS = 0.1  # smoothed NGSIM positions of a standing car still drift at up to ~0.05 m/s


@dataclass(frozen=True)
class CommonRoadUnit:
    window: str  # traffic window id: the stem of its first file (by name)
    files: tuple[str, ...]  # every file of the window, by name
    location: str
    split: str  # "train" | "test"
    # (file, clock offset in steps) of each distinct recording to read; empty: files[0] alone, offset 0.
    clocks: tuple[tuple[str, int], ...] = ()

    @property
    def recordings(self) -> tuple[tuple[str, int], ...]:
        return self.clocks or ((self.files[0], 0),)


def location_of(stem: str) -> str:
    """USA_US101-10_1_T-1 -> USA_US101 (CommonRoad ids: COUNTRY_SCENE-CONFIG_...)."""
    return stem.split("-", 1)[0]


def work_units(cfg: Config) -> list[CommonRoadUnit]:
    root = Path(cfg.data.root)
    files = sorted(root.glob("*.xml"))
    if not files:
        raise DataError(root, "data.root", "a folder with CommonRoad *.xml files", reason="no_input_files")
    traffic: dict[str, list[XmlTraffic]] = defaultdict(list)
    unreadable: dict[str, list[list[WindowFile]]] = defaultdict(list)
    for f in files:
        try:
            traffic[location_of(f.stem)].append(read_traffic(f))
        except DataError:  # its own window: unit_samples reports the error under data.on_error
            unreadable[location_of(f.stem)].append([WindowFile(str(f), 0, False)])
    cr = cfg.data.commonroad
    per_location = []
    for location in sorted(traffic.keys() | unreadable.keys()):
        windows = sorted(traffic_windows(traffic[location]) + unreadable[location], key=lambda w: w[0].path)
        test = _test_windows([Path(w[0].path).stem for w in windows], location, cr)
        per_location.append([_unit(w, location, test) for w in windows])
    units = [loc[rank] for rank in range(max(map(len, per_location))) for loc in per_location if rank < len(loc)]
    return units[: cfg.data.max_files] if cfg.data.max_files > 0 else units


def _unit(window: list[WindowFile], location: str, test: set[str]) -> CommonRoadUnit:
    name = Path(window[0].path).stem
    return CommonRoadUnit(name, tuple(f.path for f in window), location, "test" if name in test else "train",
                          tuple((f.path, f.offset) for f in window if not f.duplicate))


def _test_windows(windows: list[str], location: str, cr: CommonRoadConfig) -> set[str]:
    if any(location.startswith(p) for p in cr.test_locations):
        return set(windows)
    ranked = sorted(windows, key=lambda w: hashlib.sha1(w.encode()).hexdigest())
    return set(ranked[: round(cr.test_window_fraction * len(windows))])


@dataclass
class _Recording:
    """One file of a window, read: its scene, its clock offset on the window's clock, where its map ends."""

    scenario: XmlScenario
    scene: GlobalScene
    offset: int
    extent: MapExtent


def unit_samples(unit: CommonRoadUnit, cfg: Config, report: SkipReport) -> Iterator[Sample]:
    """Samples of one traffic window. A vehicle at one moment of the window's clock is sampled once, from the
    recording that holds the most frames after t0 (the most agent future), the first such file on ties; t0
    runs on the window's clock (meta t0), every stride_s of it; meta["file"] names the file it was built from."""
    cr = cfg.data.commonroad
    recordings = []
    for path, offset in unit.recordings:
        try:
            scn = read_scenario(path)
            recordings.append(_Recording(scn, scene_from_scenario(scn, cr, unit.window, unit.location), offset,
                                         map_extent(scn)))
        except DataError as err:
            report.handle(err)
    for r, ego, t0 in _sample_windows(recordings, cr, report):
        rec = recordings[r]
        track = rec.scene.tracks[ego]
        where = f"{unit.window}: ego {track.token} at t0 step {rec.offset + t0}"
        if rec.extent.runs_off(box_corners(track.states[t0 : t0 + FUTURE_FRAMES + 1], track.length, track.width)):
            report.skip("ego_runs_off_the_map", f"{where} reaches a dead end of the lanelet network")
            continue
        sample = build_sample(rec.scene, ego, t0, render=cfg.data.render, radius_m=cr.radius_m)
        if not len(sample.map.route):
            report.skip("no_route", f"{where} is not on the lane graph")
            continue
        sample.meta["t0"] = round((rec.offset + t0) * rec.scene.dt, 6)
        sample.meta["file"] = Path(rec.scenario.path).stem
        sample.meta["split"] = unit.split
        yield sample


def _sample_windows(recordings: list[_Recording], cr: CommonRoadConfig, report: SkipReport
                    ) -> list[tuple[int, int, int]]:
    """(recording, ego track, t0 on its timeline) of every sample to build, ordered by recording, vehicle, t0.
    Vehicles too short in every recording are counted once each; a vehicle-moment offered by several
    recordings is built from one of them and the others are counted as duplicates."""
    best: dict[tuple[str, int], tuple[tuple[int, int], int, int, int]] = {}
    short: set[str] = set()
    long: set[str] = set()
    for r, rec in enumerate(recordings):
        stride = round(cr.stride_s / rec.scene.dt)
        total = len(rec.scene.tracks[0].valid) if rec.scene.tracks else 0
        candidates, too_short = ego_candidates(rec.scenario, rec.scene, cr)
        short |= too_short
        long |= {rec.scene.tracks[e].token for e in candidates}
        for ego in candidates:
            valid = rec.scene.tracks[ego].valid
            for t0 in range(-rec.offset % stride, len(valid), stride):  # on the window clock's stride grid
                lo, hi = t0 - HISTORY_FRAMES, t0 + FUTURE_FRAMES
                if lo < 0 or hi >= len(valid) or not valid[lo : hi + 1].all():
                    continue
                key = (rec.scene.tracks[ego].token, rec.offset + t0)
                rank = (total - t0, -r)
                if key in best:
                    report.skip("duplicate_sample", f"ego {key[0]} at window step {key[1]} is in several files")
                    if best[key][0] >= rank:
                        continue
                best[key] = (rank, r, ego, t0)
    for _ in short - long:
        report.skip("ego_track_too_short")
    return sorted((r, ego, t0) for _, r, ego, t0 in best.values())


def ego_candidates(scn: XmlScenario, scene: GlobalScene, cr: CommonRoadConfig) -> tuple[list[int], set[str]]:
    """Dynamic vehicles with a gap-free record of at least min_track_s, and the ids of the shorter ones."""
    need = round(cr.min_track_s / scene.dt)
    out, short = [], set()
    for i, (obstacle, track) in enumerate(zip(scn.obstacles, scene.tracks)):
        if obstacle.static or obstacle.type not in VEHICLE_TYPES:
            continue
        if _longest_run(track.valid) - 1 >= need:
            out.append(i)
        else:
            short.add(track.token)
    return out, short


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
        axle = ego_params_from_box(o.length, o.width).rear_axle_to_center
        for seg in np.split(np.arange(len(steps)), breaks):
            smoothed = smooth_segment(xy[seg], ori[seg], AGENT_DT, cr.smoothing_window, cr.derivative_window,
                                      cr.smoothing_order)
            smoothed[:, 2] = rear_axle_heading(smoothed[0, 2], xy[seg], AGENT_DT, axle, cr.smoothing_window,
                                               cr.smoothing_order)
            states[steps[seg]] = smoothed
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


def rear_axle_heading(initial: float, xy: np.ndarray, dt: float, rear_axle_to_center: float, window: int,
                      order: int) -> np.ndarray:
    """Headings (N,) of a rigid car whose rear axle, rear_axle_to_center behind its box centre, does not slip,
    driven along the centre positions xy (N, 2), starting from `initial`: over each step of arc length ds the
    heading turns towards the centre's course c as a trailer towards its hitch, tan((h - c) / 2) shrinking by
    exp(-ds / rear_axle_to_center). Course and ds come from the Savitzky-Golay derivative over `window`; below
    HEADING_SPEED_FLOOR_MPS, the jitter of positions of a standing car, nothing turns. So the heading holds while
    a car stands or creeps (where recorded NGSIM orientations swing by up to 0.23 rad, and CommonRoad's hold a
    stale value through a slow turn), lags the course by the slip d * curvature in a turn, and the rear axle
    that the builder derives from it moves along it, as the replaying bicycle model's does."""
    velocity = _savgol(xy, window, order, 1, dt)
    speed = np.maximum(np.hypot(velocity[:, 0], velocity[:, 1]) - HEADING_SPEED_FLOOR_MPS, 0.0)
    course = np.arctan2(velocity[:, 1], velocity[:, 0])
    decay = np.exp(-0.5 * (speed[1:] + speed[:-1]) * dt / rear_axle_to_center)
    mid_course = course[:-1] + 0.5 * wrap_angle(course[1:] - course[:-1])
    heading = np.empty(len(xy))
    heading[0] = initial
    for k in range(len(xy) - 1):
        off = np.tan(0.5 * wrap_angle(heading[k] - mid_course[k])) * decay[k]
        heading[k + 1] = mid_course[k] + 2.0 * np.arctan(off)
    return wrap_angle(heading)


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

