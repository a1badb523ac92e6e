"""Per-frame latency of a planner as an ASD stream runs it: each scene, one at a time, a full-step frame (the merged
prefill + goal, then decision - draft - reflect) then a lite-step frame (the prompt alone, the full frame's plan
carried, 1 + decode.lite_k_edit steps), and the mean of the two, which is an alternating stream's latency per
frame."""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from pipeline.config import DecodeConfig, ExportConfig
from pipeline.decode.asd import lite_plan
from pipeline.decode.plan import plan_cached
from pipeline.deploy.parity import carried_standing_still
from pipeline.deploy.protocol import DeployedPlanner
from pipeline.model.inputs import PlannerInputs
from pipeline.provenance import machine_record

FRAMES = ExportConfig.LATENCY_FRAMES  # export.latency_budget_ms's keys
QUANTILES = (50, 90, 99)


def _quantiles(ms: list[float]) -> dict[str, float]:
    return {f"p{q}": float(np.percentile(ms, q)) for q in QUANTILES} | {"mean": float(np.mean(ms))}


@torch.no_grad()
def latency_report(runtime: DeployedPlanner, inputs: PlannerInputs, decode: DecodeConfig, warmup: int,
                   rounds: int) -> dict:
    """Milliseconds per frame over `rounds` passes over the scenes of `inputs`, after `warmup` full and lite frames
    (first runs allocate and pick kernels); p50, p90, p99 and the mean of each frame kind and of their average."""
    load_at_start = os.getloadavg()[0]
    scenes = [inputs.select(torch.tensor([i])) for i in range(inputs.batch_size)]

    def full(scene: PlannerInputs) -> torch.Tensor:
        return plan_cached(runtime, runtime.encode_prompt_with_goal(scene), decode).final_tokens[:, 0, 0]

    def lite(scene: PlannerInputs, previous: torch.Tensor) -> None:
        lite_plan(runtime, runtime.encode_prompt(scene), carried_standing_still(runtime.tokenizer, previous), decode)

    for i in range(warmup):
        scene = scenes[i % len(scenes)]
        lite(scene, full(scene))
    ms: dict[str, list[float]] = {kind: [] for kind in FRAMES}
    for _ in range(rounds):
        for scene in scenes:
            start = time.perf_counter()
            previous = full(scene)
            middle = time.perf_counter()
            lite(scene, previous)
            end = time.perf_counter()
            ms["full"].append(1e3 * (middle - start))
            ms["lite"].append(1e3 * (end - middle))
            ms["average"].append(1e3 * (end - start) / 2)
    return {
        "scenes": len(scenes), "rounds": rounds, "warmup_frames": warmup, "frames_per_kind": len(ms["full"]),
        "decode": {"n_goals": decode.n_goals, "s_draft": decode.s_draft, "k_edit": decode.k_edit,
                   "lite_k_edit": decode.lite_k_edit, "greedy": decode.greedy},
        **{f"{kind}_ms": _quantiles(values) for kind, values in ms.items()},
        "machine": {**machine_record(load_at_start), "torch_threads": torch.get_num_threads()},
    }
