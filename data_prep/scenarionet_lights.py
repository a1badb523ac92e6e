"""A ScenarioNet scenario's `dynamic_map_states` -> which lanes have a red light at each step of its clock.

MetaDrive's scenario description keeps one entry per light: `type` TRAFFIC_LIGHT, `lane` (the id of the lane it
controls: nuPlan's lane connector, Waymo's lane through the junction), `stop_point`, and `state.object_state`, one
status per step. Converters write MetaDrive's simplified statuses (TRAFFIC_LIGHT_RED / _YELLOW / _GREEN /
_UNKNOWN, nuPlan's) or Waymo's own LANE_STATE_* names, some older ones Waymo's integer enum (0 ... 8). Red is
LANE_STATE_STOP, LANE_STATE_ARROW_STOP and TRAFFIC_LIGHT_RED; a flashing red (LANE_STATE_FLASHING_STOP) is a
stop sign (stop, then go) and, with yellow, green and unknown, is no stop line. Sources without light states
(nuScenes) export an empty dict: their samples carry no red lights, and PDM-Closed drives through junctions.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import DataError

RED = frozenset({"LANE_STATE_STOP", "LANE_STATE_ARROW_STOP", "TRAFFIC_LIGHT_RED"})
NOT_RED = frozenset({"LANE_STATE_UNKNOWN", "LANE_STATE_ARROW_CAUTION", "LANE_STATE_ARROW_GO", "LANE_STATE_CAUTION",
                     "LANE_STATE_GO", "LANE_STATE_FLASHING_STOP", "LANE_STATE_FLASHING_CAUTION",
                     "TRAFFIC_LIGHT_YELLOW", "TRAFFIC_LIGHT_GREEN", "TRAFFIC_LIGHT_UNKNOWN"})
WAYMO_ENUM = ("LANE_STATE_UNKNOWN", "LANE_STATE_ARROW_STOP", "LANE_STATE_ARROW_CAUTION", "LANE_STATE_ARROW_GO",
              "LANE_STATE_STOP", "LANE_STATE_CAUTION", "LANE_STATE_GO", "LANE_STATE_FLASHING_STOP",
              "LANE_STATE_FLASHING_CAUTION")


def red_light_timelines(path: str, states, lane_ids: set[str], total: int) -> tuple[dict[str, np.ndarray], list[str]]:
    """lane id -> (total,) bool, red at each step (several lights on one lane: red if any is), and notes for
    meta["fixes"] (lights whose lane is not in the map, dropped). Malformed entries raise DataError naming the
    file and the field."""
    if states is None:
        return {}, []
    if not isinstance(states, dict):
        raise DataError(path, "dynamic_map_states", "a dict of light id -> light state dict", reason="bad_scenario")
    red: dict[str, np.ndarray] = {}
    unknown_lanes = 0
    for key, light in states.items():
        where = f"dynamic_map_states[{key}]"
        if not isinstance(light, dict) or not isinstance(light.get("state"), dict):
            raise DataError(path, where, "a dict with type, lane and state.object_state", reason="bad_scenario")
        if light.get("type", "TRAFFIC_LIGHT") != "TRAFFIC_LIGHT":
            continue
        status = light["state"].get("object_state")
        if not isinstance(status, (list, tuple, np.ndarray)) or len(status) != total:
            raise DataError(path, f"{where}.state.object_state", f"{total} light statuses, one per step of "
                            "metadata.ts", reason="bad_scenario")
        lane = str(light.get("lane"))
        if light.get("lane") is None or lane not in lane_ids:
            unknown_lanes += 1
            continue
        steps = np.array([_is_red(path, f"{where}.state.object_state[{t}]", s) for t, s in enumerate(status)], bool)
        red[lane] = red[lane] | steps if lane in red else steps
    notes = [f"{unknown_lanes} traffic lights of lanes not in the map dropped"] if unknown_lanes else []
    return red, notes


def _is_red(path: str, where: str, status) -> bool:
    if status is None:
        return False
    if isinstance(status, (int, np.integer)) and not isinstance(status, bool) and 0 <= status < len(WAYMO_ENUM):
        status = WAYMO_ENUM[status]
    if status in RED:
        return True
    if status in NOT_RED:
        return False
    raise DataError(path, where, f"a light status among {sorted(RED | NOT_RED)}, Waymo's 0 ... 8 or None, got "
                    f"{status!r}", reason="bad_scenario")
