"""Small synthetic Samples in the ego frame: a straight multi-lane road with constant-velocity objects.

For tests that need a hand-checkable scene and for the PDMS benchmark; not a data source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.scene import (
    AGENT_FRAMES,
    AGENT_TYPES,
    COMMAND_STRAIGHT,
    FUTURE_STEPS,
    HISTORY_STEPS,
    PLAN_DT,
    Agents,
    Lane,
    MapData,
    MapPolygon,
    Sample,
)


@dataclass
class ObjectSpec:
    """An object at box centre (x, y) at t0 moving at constant (vx, vy) along `heading`."""

    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    heading: float = 0.0
    type: str = "VEHICLE"
    length: float = 4.5
    width: float = 2.0
    first_frame: int = 0  # observed from this 10 Hz frame ...
    last_frame: int = AGENT_FRAMES - 1  # ... to this one


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], np.float32)


def straight_road(ego_speed: float = 10.0, objects: tuple[ObjectSpec, ...] = (), lanes: int = 2,
                  lane_width: float = 3.5, x_range: tuple[float, float] = (-60.0, 240.0),
                  speed_limit: float | None = None, roadblock_y: tuple[float, float] | None = None,
                  ego_y: float = 0.0, name: str = "straight") -> Sample:
    """Ego at the origin heading +x at ego_speed, in lane 0 (centred on y = 0); lane i is i lanes to the left.

    The roadblock spans all lanes (or y in roadblock_y); every lane is on the route, as NAVSIM's route lanes
    are all the lanes of the route roadblocks; the route centreline is lane 0's.
    """
    x0, x1 = x_range
    lo = -lane_width / 2
    hi = lo + lanes * lane_width
    rb = roadblock_y if roadblock_y is not None else (lo, hi)
    polygons = [MapPolygon("roadblock", "ROADBLOCK", _rect(x0, x1, rb[0], rb[1]))]
    lane_list = []
    for i in range(lanes):
        y0 = lo + i * lane_width
        polygons.append(MapPolygon(f"lane_{i}", "LANE", _rect(x0, x1, y0, y0 + lane_width)))
        lane_list.append(Lane(f"lane_{i}", np.array([[x0, i * lane_width], [x1, i * lane_width]], np.float32),
                              left=f"lane_{i + 1}" if i + 1 < lanes else None,
                              right=f"lane_{i - 1}" if i > 0 else None, speed_limit=speed_limit))
    route = np.stack([np.linspace(x0, x1, 61), np.zeros(61)], axis=-1).astype(np.float32)

    t = np.arange(AGENT_FRAMES) * 0.1
    states = np.zeros((len(objects), AGENT_FRAMES, 5), np.float32)
    valid = np.zeros((len(objects), AGENT_FRAMES), bool)
    for i, o in enumerate(objects):
        states[i, :, 0] = o.x + o.vx * t
        states[i, :, 1] = o.y + o.vy * t
        states[i, :, 2] = o.heading
        states[i, :, 3] = o.vx
        states[i, :, 4] = o.vy
        valid[i, o.first_frame:o.last_frame + 1] = True
    agents = Agents(
        tokens=[f"obj_{i}" for i in range(len(objects))],
        types=np.array([AGENT_TYPES.index(o.type) for o in objects], np.int8),
        size=np.array([[o.length, o.width, 1.6] for o in objects], np.float32).reshape(-1, 3),
        states=states, valid=valid,
    )
    history_t = (np.arange(HISTORY_STEPS) - (HISTORY_STEPS - 1)) * PLAN_DT
    history = np.zeros((HISTORY_STEPS, 7), np.float32)
    history[:, 0] = ego_speed * history_t
    history[:, 1] = ego_y
    history[:, 3] = ego_speed
    expert = np.stack([ego_speed * PLAN_DT * np.arange(1, FUTURE_STEPS + 1), np.full(FUTURE_STEPS, ego_y),
                       np.zeros(FUTURE_STEPS)], axis=-1).astype(np.float32)
    return Sample(ego_history=history, command=COMMAND_STRAIGHT, instruction="go straight", expert=expert,
                  agents=agents, map=MapData(polygons, lane_list, route, [f"lane_{i}" for i in range(lanes)]),
                  cameras=None, meta={"source": "synthetic", "log": name, "ego_id": "ego", "t0": 0.0,
                                      "split": "test", "ego": {}})


def busy_road(seed: int, n_objects: int = 40, lanes: int = 3, ego_speed: float = 12.0) -> Sample:
    """A road with n_objects vehicles (some parked, a few cones) from 60 m behind to 150 m ahead, none at the ego."""
    rng = np.random.default_rng(seed)
    objects = []
    while len(objects) < n_objects:
        lane = int(rng.integers(lanes))
        x = float(rng.uniform(-60.0, 150.0))
        kind = rng.random()
        if abs(x) < (15.0 if lane == 0 else 7.0) or (lane == 0 and kind < 0.25 and 0 < x < 45.0):
            continue  # nothing at the ego at t0, nothing static closer ahead than a 3 m/s^2 stop needs
        if kind < 0.1:
            objects.append(ObjectSpec(x, lane * 3.5 + rng.uniform(-1, 1), type="TRAFFIC_CONE", length=0.5, width=0.5))
        elif kind < 0.25:
            objects.append(ObjectSpec(x, lane * 3.5, vx=0.0))
        else:
            objects.append(ObjectSpec(x, lane * 3.5 + rng.uniform(-0.3, 0.3), vx=float(rng.uniform(5, 16))))
    return straight_road(ego_speed, tuple(objects), lanes=lanes, speed_limit=15.0, name=f"busy_{seed}")
