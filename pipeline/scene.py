"""The Sample: one planning frame, NAVSIM-shaped, in the ego rear-axle frame at t0.

Every source (highway-env, CommonRoad/NGSIM, NAVSIM logs) produces Samples; shards store them; the model,
the PDM scorer and the RL rollout read them. Coordinates: x forward, y left, metres, radians; velocities in
the ego frame at t0 (not each object's body frame). Agent boxes are given at their geometric centre, ego
poses at the rear axle (as in NAVSIM).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HISTORY_STEPS = 4  # t = -1.5, -1.0, -0.5, 0 s
FUTURE_STEPS = 8  # t = 0.5 ... 4.0 s
PLAN_DT = 0.5
AGENT_DT = 0.1
# NAVSIM v1.1's metric cache holds 5 s of ground truth at 10 Hz (51 frames): TTC looks up to 0.9 s past the
# 4 s horizon (observation index t + 9 for t <= 40). Frames past the end of a recording are marked invalid.
AGENT_FRAMES = 51

EGO_HISTORY_FIELDS = ("x", "y", "heading", "vx", "vy", "ax", "ay")
AGENT_STATE_FIELDS = ("x", "y", "heading", "vx", "vy")

COMMANDS = ("left", "straight", "right", "unknown")
COMMAND_LEFT, COMMAND_STRAIGHT, COMMAND_RIGHT, COMMAND_UNKNOWN = range(4)

# NAVSIM object classes. The first three are agents (an at-fault collision gives NC 0), the rest static (0.5).
AGENT_TYPES = ("VEHICLE", "PEDESTRIAN", "BICYCLE", "TRAFFIC_CONE", "BARRIER", "CZONE_SIGN", "GENERIC_OBJECT")
MOVING_AGENT_TYPES = frozenset({"VEHICLE", "PEDESTRIAN", "BICYCLE"})

# nuPlan map layers as the PDM scorer uses them. ROADBLOCK, INTERSECTION and CARPARK_AREA are drivable;
# LANE and LANE_CONNECTOR polygons serve the multiple-lanes and on-route tests only.
POLYGON_TYPES = ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA", "LANE", "LANE_CONNECTOR")
DRIVABLE_POLYGON_TYPES = frozenset({"ROADBLOCK", "INTERSECTION", "CARPARK_AREA"})
LANE_POLYGON_TYPES = frozenset({"LANE", "LANE_CONNECTOR"})


@dataclass
class EgoParams:
    """Ego vehicle geometry. Defaults: nuPlan's Chrysler Pacifica, which NAVSIM scores every plan with."""

    length: float = 5.176
    width: float = 2.297
    rear_axle_to_center: float = 1.461
    wheel_base: float = 3.089
    height: float = 1.777


@dataclass
class Agents:
    """Every other object. A = number of objects, T = AGENT_FRAMES (t = 0, 0.1, ..., 5.0 s)."""

    tokens: list[str]
    types: np.ndarray  # (A,) int8, index into AGENT_TYPES
    size: np.ndarray  # (A, 3) float32: length, width, height
    states: np.ndarray  # (A, T, 5) float32: box-centre x, y, heading, vx, vy
    valid: np.ndarray  # (A, T) bool: the object exists (is observed) at that frame

    @staticmethod
    def empty(frames: int = AGENT_FRAMES) -> Agents:
        return Agents(
            tokens=[],
            types=np.zeros(0, np.int8),
            size=np.zeros((0, 3), np.float32),
            states=np.zeros((0, frames, len(AGENT_STATE_FIELDS)), np.float32),
            valid=np.zeros((0, frames), bool),
        )

    def __len__(self) -> int:
        return len(self.tokens)


@dataclass
class MapPolygon:
    id: str
    type: str  # one of POLYGON_TYPES
    exterior: np.ndarray  # (P, 2) float32, closed or open ring


@dataclass
class Lane:
    """A lane's centreline and topology. Its polygon, if any, is the MapPolygon with the same id."""

    id: str
    centerline: np.ndarray  # (P, 2) float32
    successors: list[str] = field(default_factory=list)
    left: str | None = None
    right: str | None = None
    speed_limit: float | None = None  # m/s, None where the map has none


@dataclass
class MapData:
    polygons: list[MapPolygon]
    lanes: list[Lane]
    route: np.ndarray  # (R, 2) float32: the route centreline that ego progress is measured along
    route_lane_ids: list[str]
    # Lanes / lane connectors whose traffic light is red at t0 (NAVSIM's traffic_lights with is_red). On the
    # route, their polygons are PDM-Closed's stop lines; empty where the source records no light states.
    red_lights: list[str] = field(default_factory=list)

    def polygons_of(self, types: frozenset[str] | set[str]) -> list[MapPolygon]:
        return [p for p in self.polygons if p.type in types]


@dataclass
class Sample:
    ego_history: np.ndarray  # (4, 7) float32, EGO_HISTORY_FIELDS at t = -1.5 ... 0 s (rear axle)
    command: int  # index into COMMANDS
    instruction: str  # the command and a maneuver hint in words
    expert: np.ndarray  # (8, 3) float32: x, y, heading at t = 0.5 ... 4.0 s (rear axle)
    agents: Agents
    map: MapData
    cameras: np.ndarray | None  # (2, 3, H, W, 3) uint8: frames (t0 - 0.5 s, t0) x cams (left-front, front, right-front)
    meta: dict  # source, log, ego_id, t0, split, and "ego": EgoParams fields as a dict

    @property
    def ego_params(self) -> EgoParams:
        return EgoParams(**self.meta.get("ego", {}))

    @property
    def ego_cluster(self) -> str:
        """log|ego_id: one ego's frames in one log, which score alike (the bootstrap's cluster)."""
        return f"{self.meta['log']}|{self.meta['ego_id']}"

    @property
    def key(self) -> str:
        """A stable identifier: source, log/window, ego and time."""
        m = self.meta
        return f"{m['source']}|{m['log']}|{m['ego_id']}|{float(m['t0']):.2f}"
