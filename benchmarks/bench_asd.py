"""Alternating Step Decode against the full pipeline on every frame: PDMS on a checkpoint's test streams, and the
latency of a full-step and a lite-step frame.

Frames are the test split's samples in order (each ego's frames 0.5 s apart); each ego's stream alternates
full-step and lite-step frames (pipeline.decode.asd: S' = 1 + k_edit steps on the previous plan carried into
the current frame). Both runs are greedy with one goal; the full-step frames are the same in both, so the
comparison is on the lite-step frames, paired scene by scene, with the bootstrap over egos. Latency: median
wall time of one scene's frame (prompt encoding included), one torch thread, after a warm-up.

.venv/bin/python benchmarks/bench_asd.py --checkpoint outputs/sft/last.ckpt [--data data/shards]
    [--max-scenes N] [--k-edit 1] [--frames 50]  -> prints, writes outputs/benchmarks/asd.json
"""

from __future__ import annotations

import dataclasses
import argparse
import itertools
import os
import platform
from pathlib import Path

import numpy as np
import torch

from bench_planning import timed_ms
from data_prep import shards
from pipeline.evaluation.bootstrap import ClusterBootstrap
from pipeline.decode.asd import carry_plan, lite_frames, lite_plan, previous_frames
from pipeline.evaluation.baselines import METRICS
from pipeline.evaluation.scoring import CandidateScoring
from pipeline.decode.plan import plan, plan_cached
from pipeline.io import atomic_write_json
from pipeline.model.inputs import inputs_from_samples
from pipeline.model.checkpoint import load_planner

OUT = Path(__file__).resolve().parent.parent / "outputs" / "benchmarks" / "asd.json"
BATCH = 16


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="outputs/sft/last.ckpt")
    parser.add_argument("--data", default="data/shards")
    parser.add_argument("--max-scenes", type=int, default=0, help="the first N test frames (0: all)")
    parser.add_argument("--k-edit", type=int, default=1, help="AutoEdit rounds of a lite-step frame")
    parser.add_argument("--frames", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    planner, cfg = load_planner(args.checkpoint)
    decode = dataclasses.replace(cfg.decode, n_goals=1, greedy=True)
    samples = list(itertools.islice(shards.read_samples(args.data, "test"), args.max_scenes or None))
    previous = previous_frames(samples)
    lite = lite_frames(previous)

    full_poses = []
    with torch.no_grad():
        for start in range(0, len(samples), BATCH):  # full-step plans for every frame
            batch = samples[start : start + BATCH]
            tokens = plan(planner, inputs_from_samples(batch, planner.spec), decode).final_tokens[:, 0, 0]
            full_poses.append(planner.tokenizer.to_poses(tokens).double().numpy())
        full = np.concatenate(full_poses)
        full_xy = torch.from_numpy(full[..., :2]).float()
        asd = full.copy()
        lite_idx = [i for i, is_lite in enumerate(lite) if is_lite]
        for start in range(0, len(lite_idx), BATCH):  # lite-step frames from the full plan of the frame before
            idx = lite_idx[start : start + BATCH]
            batch = [samples[i] for i in idx]
            prev_pose = torch.tensor(np.stack([s.ego_history[-2, :3] for s in batch]), dtype=torch.float32)
            carried = carry_plan(full_xy[[previous[i] for i in idx]], prev_pose)
            cache = planner.encode_prompt(inputs_from_samples(batch, planner.spec))
            tokens = lite_plan(planner, cache, carried, decode, k_edit=args.k_edit).final
            asd[idx] = planner.tokenizer.to_poses(tokens).double().numpy()

    with CandidateScoring(cfg.pdms) as scoring:
        scores = {m: [] for m in METRICS}
        for start in range(0, len(samples), BATCH):
            chunk = slice(start, start + BATCH)
            got = scoring.score(samples[chunk], np.stack([full[chunk], asd[chunk]], axis=1))
            for m in METRICS:
                scores[m].append(got[m])
    scores = {m: np.concatenate(v) for m, v in scores.items()}  # (N, 2): full pipeline, ASD
    on_lite = np.asarray(lite)
    clusters = [s.ego_cluster for s in samples]
    lite_boot = ClusterBootstrap([c for c, is_lite in zip(clusters, lite) if is_lite], 2000)
    all_boot = ClusterBootstrap(clusters, 2000)

    inputs = inputs_from_samples(samples[1:2], planner.spec)
    carried = carry_plan(full_xy[:1], torch.zeros(1, 3))
    with torch.no_grad():
        full_ms = timed_ms(lambda: plan_cached(planner, planner.encode_prompt(inputs), decode), args.frames, 5)
        lite_ms = timed_ms(lambda: lite_plan(planner, planner.encode_prompt(inputs), carried, decode,
                                             k_edit=args.k_edit), args.frames, 5)

    def summary(boot: ClusterBootstrap, rows: np.ndarray) -> dict:
        out = {}
        for m in METRICS:
            a, b = scores[m][rows, 0], scores[m][rows, 1]
            out[m] = {"full": 100 * float(a.mean()), "asd": 100 * float(b.mean()),
                      "asd_minus_full": boot.mean(b - a).as_dict(100)}
        return out

    report = {
        "checkpoint": args.checkpoint, "data": args.data, "frames": len(samples), "lite_frames": int(on_lite.sum()),
        "k_edit_lite": args.k_edit, "decode": {"s_draft": decode.s_draft, "k_edit": decode.k_edit},
        "all_frames": summary(all_boot, np.ones(len(samples), bool)), "lite_frames_only": summary(lite_boot, on_lite),
        "latency_ms_median": {"full_step": float(np.median(full_ms)), "lite_step": float(np.median(lite_ms))},
        "machine": {"cpu": platform.machine(), "cores": os.cpu_count(), "load_average_1m": os.getloadavg()[0],
                    "torch": torch.__version__, "torch_threads": 1},
    }
    for part in ("all_frames", "lite_frames_only"):
        p = report[part]["pdms"]
        d = p["asd_minus_full"]
        print(f"{part}: PDMS full {p['full']:.1f}, ASD {p['asd']:.1f}, ASD - full {d['mean']:+.2f} "
              f"[{d['low']:+.2f}, {d['high']:+.2f}]")
    print(f"{len(samples)} frames, {report['lite_frames']} lite; latency per frame: full step "
          f"{report['latency_ms_median']['full_step']:.1f} ms, lite step {report['latency_ms_median']['lite_step']:.1f} ms")
    atomic_write_json(OUT, report)
    print(f"-> {OUT}")


if __name__ == "__main__":
    main()
