"""Left-right mirror augmentation: a Sample reflected in the ego's x axis (y -> -y), as a whole world.

Every geometric field flips (positions' y, headings, lateral velocities and accelerations; polygons, lanes and
their left/right neighbours, the route), the instruction and command swap left and right, and the cameras swap
left-front with right-front with each image flipped horizontally: with a rig symmetric about the ego's axis (camera
yaws that are each other's negatives, mounted on the axis) that is the render of the mirrored world, so the
prompt and the targets stay consistent. The mirrored world drives on the other side of the road; what the planner
learns from it is to read lanes, agents and the road's shape off the cameras, from twice the scenes.
"""

from __future__ import annotations

import random
import re
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from pipeline.scene import (
    AGENT_STATE_FIELDS,
    COMMAND_LEFT,
    COMMAND_RIGHT,
    EGO_HISTORY_FIELDS,
    Agents,
    Lane,
    MapData,
    MapPolygon,
    Sample,
)

_EGO_FLIP = [EGO_HISTORY_FIELDS.index(f) for f in ("y", "heading", "vy", "ay")]
_AGENT_FLIP = [AGENT_STATE_FIELDS.index(f) for f in ("y", "heading", "vy")]
_SIDES = re.compile(r"\b(left|right)\b", re.IGNORECASE)


def _negate(a: np.ndarray, columns: Sequence[int]) -> np.ndarray:
    out = a.copy()
    out[..., columns] = -out[..., columns]
    return out


def _swap_sides(text: str) -> str:
    def swap(m: re.Match) -> str:
        word = "right" if m.group(0).lower() == "left" else "left"
        return word.capitalize() if m.group(0)[0].isupper() else word

    return _SIDES.sub(swap, text)


def _mirror_map(m: MapData) -> MapData:
    flip_y = [1]
    return MapData(
        polygons=[MapPolygon(p.id, p.type, _negate(p.exterior, flip_y)) for p in m.polygons],
        lanes=[Lane(lane.id, _negate(lane.centerline, flip_y), list(lane.successors), left=lane.right, right=lane.left,
                    speed_limit=lane.speed_limit) for lane in m.lanes],
        route=_negate(m.route, flip_y),
        route_lane_ids=list(m.route_lane_ids),
        red_lights=list(m.red_lights),
    )


def mirror_sample(sample: Sample) -> Sample:
    """The sample reflected in the ego's x axis; meta["mirrored"] records it (the key is unchanged)."""
    command = {COMMAND_LEFT: COMMAND_RIGHT, COMMAND_RIGHT: COMMAND_LEFT}.get(sample.command, sample.command)
    agents = sample.agents
    return replace(
        sample,
        ego_history=_negate(sample.ego_history, _EGO_FLIP),
        command=command,
        instruction=_swap_sides(sample.instruction),
        expert=_negate(sample.expert, [1, 2]),
        agents=Agents(list(agents.tokens), agents.types.copy(), agents.size.copy(),
                      _negate(agents.states, _AGENT_FLIP), agents.valid.copy()),
        map=_mirror_map(sample.map),
        cameras=None if sample.cameras is None else np.ascontiguousarray(sample.cameras[:, ::-1, :, ::-1]),
        meta={**sample.meta, "mirrored": not sample.meta.get("mirrored", False)},
    )


def symmetric_rig(yaws_deg: Sequence[float]) -> bool:
    """Camera yaws (in the cameras' order) that a left-right flip maps onto themselves, reversed."""
    return all(abs(a + b) < 1e-9 for a, b in zip(yaws_deg, reversed(list(yaws_deg))))


def mirror_some(samples: list[Sample], prob: float, seed: int, step: int, part: int = 0) -> list[Sample]:
    """Each sample mirrored with probability `prob`, the draws a function of (seed, step, stream part) only:
    resumes repeat them, and so does any split of the parts over ranks."""
    if prob <= 0.0:
        return samples
    rng = random.Random(f"{seed}:mirror:{step}:{part}")
    return [mirror_sample(s) if rng.random() < prob else s for s in samples]
