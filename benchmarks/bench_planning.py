"""Planning latency per frame: decision - draft - reflect for one scene, for N_g = 1 and N_g = 6 goals.

One frame = the prompt inputs already batched on the device -> the merged prefill + goal pass (once) -> top-k +
NMS -> S_draft drafting steps -> K AutoEdit rounds -> poses. Greedy, decode settings from params.yaml (S_draft, K,
top_k, NMS radius) unless overridden. Random weights: the work per frame does not depend on them (a fixed number of
steps, no early exit). Reported: median and p90 wall time over the timed frames after a warm-up, and the median of
each part: the prompt encoding alone (an ASD lite frame's), the merged prefill + goal (a full frame's), the goal
pass on its own (an action pass over the fully masked block) with NMS, one action step over the frame's N_g rows.

Measured with 1 thread and with torch's default thread count, for the torch planner and for its ONNX
export under onnxruntime (pipeline.deploy; onnxruntime's intra-op threads set to the same count). Run:
.venv/bin/python benchmarks/bench_planning.py [--frames N] [key=value ...]  -> prints, writes
outputs/benchmarks/planning.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.config import load_config
from pipeline.decode.goals import propose_goals
from pipeline.decode.plan import plan_cached
from pipeline.decode.policy import Sampling
from pipeline.decode.protocol import goal_log_posterior
from pipeline.deploy import OnnxPlanner, export_onnx
from pipeline.deploy.graphs import example_inputs
from pipeline.io import atomic_write_json
from pipeline.model.planner import build_planner
from pipeline.tokens import ACTION_TOKENS

OUT = Path(__file__).resolve().parent.parent / "outputs" / "benchmarks" / "planning.json"


def timed_ms(fn, frames: int, warmup: int) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(frames):
        start = time.perf_counter()
        fn()
        out.append(1e3 * (time.perf_counter() - start))
    return np.asarray(out)


def measure(planner, inputs, cfg, frames: int, warmup: int) -> dict:
    """Frame latency and its parts for N_g = 1 and 6 at the current torch thread count."""
    out = {}
    with torch.no_grad():
        cache = planner.encode_prompt(inputs)
        for n_goals in (1, 6):
            decode = dataclasses.replace(cfg.decode, n_goals=n_goals, greedy=True)
            rows = torch.zeros(n_goals, dtype=torch.long)
            tokens = torch.full((n_goals, ACTION_TOKENS), planner.tokenizer.mask_id)

            def frame() -> None:
                plans = plan_cached(planner, planner.encode_prompt_with_goal(inputs), decode)
                planner.tokenizer.to_poses(plans.final_tokens)

            def goals() -> None:
                propose_goals(goal_log_posterior(planner, cache), planner.tokenizer, n_goals, decode.top_k,
                              decode.nms_radius_m, Sampling())

            total = timed_ms(frame, frames, warmup)
            out[f"n_goals_{n_goals}"] = {
                "frame_ms_median": float(np.median(total)),
                "frame_ms_p90": float(np.percentile(total, 90)),
                "prompt_ms_median": float(np.median(timed_ms(lambda: planner.encode_prompt(inputs), frames, warmup))),
                "prompt_with_goal_ms_median": float(np.median(timed_ms(
                    lambda: planner.encode_prompt_with_goal(inputs), frames, warmup))),
                "goals_ms_median": float(np.median(timed_ms(goals, frames, warmup))),
                "action_step_ms_median": float(np.median(timed_ms(
                    lambda: planner.action_logits(cache, tokens, rows), frames, warmup))),
                "action_steps": decode.s_draft + decode.k_edit,
            }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("overrides", nargs="*", help="config key=value overrides, e.g. decode.k_edit=3")
    args = parser.parse_args()
    cfg = load_config(args.overrides)
    torch.manual_seed(0)
    planner = build_planner(cfg).eval()
    inputs = example_inputs(planner, 1)
    default_threads = torch.get_num_threads()
    results = {}
    with tempfile.TemporaryDirectory() as graphs:
        export_onnx(planner, graphs)
        for threads in sorted({1, default_threads}):
            torch.set_num_threads(threads)
            runtimes = {"torch": planner, "onnxruntime": OnnxPlanner.load(graphs, planner.spec, planner.tokenizer,
                                                                           threads=threads)}
            for backend, runtime in runtimes.items():
                name = f"threads_{threads}" if backend == "torch" else f"onnxruntime_threads_{threads}"
                results[name] = r = measure(runtime, inputs, cfg, args.frames, args.warmup)
                for key, m in r.items():
                    print(f"{backend}, {threads} thread(s), {key}: {m['frame_ms_median']:.1f} ms/frame (p90 "
                          f"{m['frame_ms_p90']:.1f}); prompt {m['prompt_ms_median']:.1f} (with the goal "
                          f"{m['prompt_with_goal_ms_median']:.1f}), goal pass + NMS "
                          f"{m['goals_ms_median']:.1f}, one action step {m['action_step_ms_median']:.1f} ms x "
                          f"{m['action_steps']}")
    report = {
        "model": cfg.model.size,
        "parameters": sum(p.numel() for p in planner.parameters()),
        "prompt_tokens": planner.spec.prompt_length,
        "decode": {"s_draft": cfg.decode.s_draft, "k_edit": cfg.decode.k_edit,
                   "top_k": cfg.decode.top_k, "nms_radius_m": cfg.decode.nms_radius_m},
        "frames_timed": args.frames,
        "machine": {"cpu": platform.machine(), "cores": os.cpu_count(), "load_average_1m": os.getloadavg()[0],
                    "torch": torch.__version__},
        **results,
    }
    atomic_write_json(OUT, report)
    print(f"-> {OUT}")


if __name__ == "__main__":
    main()
