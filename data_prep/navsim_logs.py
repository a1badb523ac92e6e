"""OpenScene / NAVSIM log pickles: loading, per-frame validation and NAVSIM's scene windows.

A log pickle (`navsim_logs/<split>/<log>.pkl`) is a list of dicts, one per 2 Hz key frame (see
`../shared/reference/navsim_pdms.md` §15.1). Each frame is validated once into a `Frame`; anything malformed
raises a DataError naming the pickle, the frame index and the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data_prep.pickles import load_pickle
from pipeline.errors import DataError
from pipeline.scene import AGENT_TYPES, MOVING_AGENT_TYPES

# NAVSIM's SceneFilter for navtrain / navtest: 4 history frames (current = the last), 10 future, stride 1.
NUM_HISTORY_FRAMES = 4
NUM_FUTURE_FRAMES = 10
FRAME_INTERVAL = 1
WINDOW = NUM_HISTORY_FRAMES + NUM_FUTURE_FRAMES
CURRENT = NUM_HISTORY_FRAMES - 1
FRAME_DT = 0.5  # NavSimScenario.database_interval

CAMERAS = ("CAM_L0", "CAM_F0", "CAM_R0")  # left-front, front, right-front

# OpenScene gt_names -> pipeline.scene.AGENT_TYPES (NAVSIM's tracked_object_types, without "ego").
NAME_TO_TYPE = {
    "vehicle": "VEHICLE",
    "pedestrian": "PEDESTRIAN",
    "bicycle": "BICYCLE",
    "traffic_cone": "TRAFFIC_CONE",
    "barrier": "BARRIER",
    "czone_sign": "CZONE_SIGN",
    "generic_object": "GENERIC_OBJECT",
}


def load_log(path: str | Path) -> list[dict]:
    """The frame dicts of one log pickle."""
    path = Path(path)
    frames = load_pickle(path, "OpenScene log pickle", "navsim: unreadable log pickle")
    if not isinstance(frames, list) or not frames or not all(isinstance(f, dict) for f in frames):
        raise DataError(path, "pickle", "a non-empty list of frame dicts", reason="navsim: unreadable log pickle")
    return frames


def quaternion_yaw(q: np.ndarray) -> float:
    """Yaw of a (w, x, y, z) quaternion exactly as pyquaternion's `yaw_pitch_roll[0]`, which NAVSIM and
    OpenScene use. pyquaternion's convention is R = R_x(roll) R_y(pitch) R_z(yaw), so the cross term is
    w*z - x*y (not the aerospace z-y-x w*z + x*y); the two agree only for zero pitch and roll."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return float(np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z)))


@dataclass
class Frame:
    """One validated key frame. Poses are global (UTM) rear-axle poses; dynamics in that frame's body frame."""

    index: int  # position in the log pickle
    token: str
    timestamp_us: int
    log_name: str
    map_location: str
    pose: np.ndarray  # (3,) x, y, yaw
    dynamics: np.ndarray  # (4,) vx, vy, ax, ay
    command: int  # index into COMMANDS
    roadblock_ids: list[str]
    red_lights: list[str]  # lane connector ids whose light is red (traffic_lights' is_red)
    cameras: dict[str, str]  # CAMERAS name -> data_path relative to sensor_blobs/<split>
    boxes: np.ndarray  # (N, 7) ego frame of this frame: x, y, z, length, width, height, yaw
    types: np.ndarray  # (N,) int8 index into AGENT_TYPES
    velocities: np.ndarray  # (N, 2) ego frame of this frame; 0 for static classes
    track_tokens: list[str]


class _FrameReader:
    """Field access that raises DataError('<pickle>', 'frames[i].<field>', ...)."""

    def __init__(self, path: Path, index: int, raw: dict):
        self.path, self.index, self.raw = path, index, raw

    def error(self, field: str, expected: str, reason: str) -> DataError:
        return DataError(self.path, f"frames[{self.index}].{field}", expected, reason=f"navsim: {reason}")

    def get(self, field: str, container: dict | None = None, prefix: str = ""):
        container = self.raw if container is None else container
        if not isinstance(container, dict) or field not in container:
            raise self.error(prefix + field, "the key to be present", "missing key")
        return container[field]

    def array(self, field: str, shape: tuple, container: dict | None = None, prefix: str = "",
              finite: bool = True) -> np.ndarray:
        value = self.get(field, container, prefix)
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.error(prefix + field, f"a numeric array of shape {shape}", "malformed value") from None
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            raise self.error(prefix + field, f"shape {shape}, got {arr.shape}", "malformed value")
        if finite and not np.isfinite(arr).all():
            raise self.error(prefix + field, "finite numbers (found NaN or infinity)", "non-finite value")
        return arr


def parse_frame(path: str | Path, index: int, raw: dict) -> Frame:
    """Validate frame `index` of a log pickle into a Frame."""
    r = _FrameReader(Path(path), index, raw)
    translation = r.array("ego2global_translation", (3,))
    rotation = r.array("ego2global_rotation", (4,))
    if np.linalg.norm(rotation) < 1e-6:
        raise r.error("ego2global_rotation", "a non-zero (w, x, y, z) quaternion", "malformed value")
    dynamics = r.array("ego_dynamic_state", (4,))
    command = r.array("driving_command", (4,))
    if not (np.isin(command, (0.0, 1.0)).all() and command.sum() == 1):
        raise r.error("driving_command", "a one-hot vector of length 4 (left, straight, right, unknown)",
                      "malformed value")
    roadblock_ids = r.get("roadblock_ids")
    if not isinstance(roadblock_ids, (list, tuple)):
        raise r.error("roadblock_ids", "a list of roadblock id strings", "malformed value")
    red_lights = _red_lights(r)
    try:
        timestamp = int(r.get("timestamp"))
    except (TypeError, ValueError):
        raise r.error("timestamp", "an integer timestamp in microseconds", "malformed value") from None
    cams = r.get("cams")
    cameras = {}
    for cam in CAMERAS:
        data_path = r.get("data_path", r.get(cam, cams, "cams."), f"cams.{cam}.")
        if not isinstance(data_path, str) or not data_path:
            raise r.error(f"cams.{cam}.data_path", "a relative JPEG path", "malformed value")
        cameras[cam] = data_path
    boxes, types, velocities, tracks = _parse_annotations(r)
    return Frame(
        index=index,
        token=str(r.get("token")),
        timestamp_us=timestamp,
        log_name=str(r.get("log_name")),
        map_location=str(r.get("map_location")),
        pose=np.array([translation[0], translation[1], quaternion_yaw(rotation)]),
        dynamics=dynamics,
        command=int(np.argmax(command)),
        roadblock_ids=[str(b) for b in roadblock_ids],
        red_lights=red_lights,
        cameras=cameras,
        boxes=boxes,
        types=types,
        velocities=velocities,
        track_tokens=tracks,
    )


def _red_lights(r: _FrameReader) -> list[str]:
    lights = r.get("traffic_lights")
    pairs = lights if isinstance(lights, (list, tuple)) else None
    if pairs is None or not all(isinstance(p, (list, tuple)) and len(p) == 2 for p in pairs):
        raise r.error("traffic_lights", "a list of (lane_connector_id, is_red) pairs", "malformed value")
    bad = [p for p in pairs if isinstance(p[1], str) or p[1] not in (0, 1)]
    if bad:
        raise r.error("traffic_lights", f"is_red a bool in every (lane_connector_id, is_red) pair, got {bad[0]!r}",
                      "malformed value")
    return sorted({str(lane) for lane, red in pairs if red})


def _parse_annotations(r: _FrameReader) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    anns = r.get("anns")
    boxes = r.array("gt_boxes", (None, 7), anns, "anns.", finite=False)
    n = len(boxes)
    bad = np.flatnonzero(~np.isfinite(boxes).all(axis=1))
    if bad.size:
        raise r.error(f"anns.gt_boxes[{bad[0]}]", "finite x, y, z, length, width, height, yaw (found NaN or "
                      "infinity)", "non-finite value")
    names = list(r.get("gt_names", anns, "anns."))
    tracks = [str(t) for t in r.get("track_tokens", anns, "anns.")]
    velocity = r.array("gt_velocity_3d", (n, 3), anns, "anns.", finite=False)
    if len(names) != n or len(tracks) != n:
        raise r.error("anns", f"gt_names and track_tokens with one entry per box ({n})", "malformed value")
    unknown = sorted({str(x) for x in names} - NAME_TO_TYPE.keys())
    if unknown:
        raise r.error("anns.gt_names", f"classes among {sorted(NAME_TO_TYPE)}, got {unknown}", "unknown class")
    if len(set(tracks)) != n:
        raise r.error("anns.track_tokens", "one box per track token", "duplicate track token")
    small = np.flatnonzero((boxes[:, 3:6] <= 0).any(axis=1))
    if small.size:
        raise r.error(f"anns.gt_boxes[{small[0]}]", "length, width and height > 0", "zero-size box")
    types = np.array([AGENT_TYPES.index(NAME_TO_TYPE[str(x)]) for x in names], np.int8)
    moving = np.isin(types, [AGENT_TYPES.index(t) for t in MOVING_AGENT_TYPES])
    # NAVSIM reads velocities of agents only (static objects get 0), so only those must be finite.
    bad = np.flatnonzero(moving & ~np.isfinite(velocity[:, :2]).all(axis=1))
    if bad.size:
        raise r.error(f"anns.gt_velocity_3d[{bad[0]}]", "finite velocities for agents", "non-finite value")
    velocities = np.where(moving[:, None], velocity[:, :2], 0.0)
    return boxes, types, velocities, tracks


def scene_windows(frames: list[Frame | None]) -> tuple[list[int], int, int]:
    """NAVSIM's SceneFilter over one log: start indices of the 14-frame windows (stride FRAME_INTERVAL) whose
    current frame has a route. Returns (starts, windows dropped for no route, windows dropped for a malformed
    frame); windows too short at the end of the log are not counted, as NAVSIM never forms them."""
    starts, no_route, bad = [], 0, 0
    for start in range(0, len(frames) - WINDOW + 1, FRAME_INTERVAL):
        window = frames[start:start + WINDOW]
        if any(f is None for f in window):
            bad += 1
        elif not window[CURRENT].roadblock_ids:
            no_route += 1
        else:
            starts.append(start)
    return starts, no_route, bad

