"""Reading NAVSIM PDMS golden vectors (format "pdms-golden/1", scene schema "xcheck-pdms/1").

The files (../shared/reference/pdms_golden) hold hand-made scenes in the global frame and what the
official NAVSIM v1.1 code computes for them; the scene is turned into a ScoringScene exactly as the
official harness feeds nuPlan: 2 Hz boxes interpolated to 10 Hz by the metric-cache rule, the listed
polygons as the drivable-area map, the listed centreline.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.pdms import constants as C
from pipeline.pdms.areas import MapAreas
from pipeline.pdms.observation import Objects, interpolate_track
from pipeline.pdms.scoring_scene import ScoringScene
from pipeline.scene import AGENT_TYPES, EgoParams


@dataclass
class GoldenCase:
    name: str
    scene: ScoringScene
    proposals: np.ndarray  # (P, 8, 3) relative to the initial rear-axle pose; proposal 0 = the reference
    proposal_names: list[str]
    pairs: list[dict]  # expected["pairs"]: reference_index, agent_index, reference ROW, agent ROW


def _field(data: dict, key: str, path: Path):
    if key not in data:
        raise ValueError(f"{path}: missing field '{key}'")
    return data[key]


def load_golden(path: str | Path) -> GoldenCase:
    path = Path(path)
    doc = json.loads(path.read_text())
    if doc.get("format") != "pdms-golden/1":
        raise ValueError(f"{path}: field 'format': expected 'pdms-golden/1', got {doc.get('format')!r}")
    inp = _field(doc, "input", path)
    if inp.get("map_build", "direct") != "direct":
        raise ValueError(f"{path}: field 'input.map_build': expected 'direct'")
    if inp.get("proposal_interval_s", C.PLAN_INTERVAL_S) != C.PLAN_INTERVAL_S or inp.get("observation_hz", 2) != 2:
        raise ValueError(f"{path}: fields 'input.proposal_interval_s' / 'observation_hz': expected 0.5 / 2")

    ego = _field(inp, "ego", path)
    state = np.zeros(C.STATE_SIZE)
    state[[C.X, C.Y, C.HEADING, C.VX, C.VY, C.AX, C.AY]] = [ego[k] for k in ("x", "y", "heading", "vx", "vy",
                                                                             "ax", "ay")]
    query = np.arange(C.OBSERVATION_FRAMES) * C.DT  # the metric cache's 10 Hz grid, k * 0.1 s
    tokens, types, length, width, tracks, valid = [], [], [], [], [], []
    for agent in _field(inp, "agents", path):
        frames = agent["frames"]
        t = np.array([f["t"] for f in frames])
        rows = np.array([[f["x"], f["y"], f["heading"], f["vx"], f["vy"]] for f in frames])
        s, v = interpolate_track(t, rows, query)
        tokens.append(agent["token"])
        types.append(AGENT_TYPES.index(agent["type"]))
        length.append(agent["length"])
        width.append(agent["width"])
        tracks.append(s)
        valid.append(v)
    n = len(tokens)
    objects = Objects.from_tracks(tokens, np.array(types, np.int64), np.array(length), np.array(width),
                                  np.array(tracks).reshape(n, len(query), 5), np.array(valid).reshape(n, len(query)))

    polygons = _field(inp, "map", path)["polygons"]
    areas = MapAreas([p["id"] for p in polygons], [p["type"] for p in polygons],
                     [np.array(p["exterior"]) for p in polygons], _field(inp, "route_lane_ids", path))
    scene = ScoringScene(ego_state=state, ego=EgoParams(), objects=objects, areas=areas,
                         centerline=np.array(_field(inp, "centerline", path)),
                         timestamp_us=int(inp.get("timestamp_us", 0)))
    return GoldenCase(name=doc.get("name", path.stem), scene=scene, proposals=np.array(inp["proposals"]),
                      proposal_names=list(inp.get("proposal_names", [])), pairs=doc["expected"]["pairs"])
