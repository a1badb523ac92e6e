"""The runtime stack of paper §5 (Table 4), one optimisation at a time, on one machine: ms per planning frame.

Rows, each adding one optimisation to the row above:
1. naive: every action pass (the goal pass, each drafting step, each AutoEdit round) is a full forward over the
   prompt and the action block (`Planner.forward`), every frame a full frame; the model has no action expert
   (model.shared_ffn: action tokens through the prompt's full FFN);
2. + shared-prefix KV: the prompt encoded once per frame, every action pass over its cached K/V;
3. + merged prefill + goal: the goal pass rides along with the prompt pass (`encode_prompt_with_goal`);
4. + action-expert FFN: the compact action FFN of the paper (the default model);
5. + fused unmasking: each step one Triton kernel (decode.unmask_kernel=triton), on a CUDA device only (on a CPU
   the row is reported as not run; on --device cuda its plans are checked against row 4's);
6. + ASD: full and lite frames alternating (decode.schedule=asd); the lite frame (the carried plan, the goal
   re-drafted in one step, decode.lite_k_edit rounds) and the average of one full and one lite frame;
7. + compiled: row 6 with the prompt and action passes captured by torch.compile and replayed as CUDA graphs
   (pipeline.deploy.compiled), on a CUDA device only; its plans are checked against row 4's.

The rows' frames are timed in turns, one frame of each row after another, so a burst of other work on a shared
machine slows every row alike. Each row's frame is also run once under a counter (pipeline.deploy.cost): its
FLOPs, the bf16 bytes its matrix products read and write, its aten ops (about one kernel launch each, eagerly),
and from them a roofline estimate on an H100 and on Jetson AGX Thor (peak figures in pipeline.deploy.cost).
Beside the rows, what exact reuse of the previous frame's camera work would save in a stream: the patch embedding
of the t - 0.5 s images, which the previous frame computed as its t0 images (the ViT blocks attend over both
frames, so nothing after the patch embedding is reusable exactly); the JSON records whether embedding them apart
gives bit-identical patches.

Random weights (the work per frame does not depend on them: a fixed number of steps), greedy, decode settings
from params.yaml unless overridden, for N_g = 1 and 6 goals, on `tiny` and on a mid-size model (--mid: the overrides
below). Rows 1-3 and 4-5 are lossless: their plans are checked to be identical to the row they build on (the JSON
says so per row); rows 4 and 6 change what is planned, and their PDMS cost is measured on trained checkpoints
by the evaluate stage and stages.compare (docs/runtime_stack.md), not here.

    .venv/bin/python benchmarks/bench_stack.py [--frames 20] [--warmup 3] [--device cuda] [--models tiny,mid]
                                               [key=value ...]

--models paper times one frame per row, the counted run itself (the counter's overhead is small beside a
paper-size frame on a CPU). For each model, writes outputs/benchmarks/stack_<device>_<model>.json and the section
between the results:stack_<device>_<model> markers of docs/runtime_stack.md, as soon as that model is done; a
model that fails is recorded as failed in its JSON and the next one still runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from pipeline.config import Schedule, UnmaskKernel, load_config
from pipeline.decode.asd import lite_plan
from pipeline.decode.plan import Plans, plan_cached
from pipeline.deploy.compiled import CompiledPlanner
from pipeline.deploy.cost import ACCELERATORS, counted
from pipeline.deploy.graphs import example_inputs
from pipeline.evaluation.results import with_section
from pipeline.io import atomic_write_bytes, atomic_write_json
from pipeline.model.inputs import cameras_to_float
from pipeline.model.kv import PromptCache
from pipeline.model.planner import build_planner, parameter_counts
from pipeline.provenance import machine_record

REPO = Path(__file__).resolve().parent.parent
OUT = REPO / "outputs" / "benchmarks"
DOC = REPO / "docs" / "runtime_stack.md"
MID = ["model.d_model=384", "model.n_layers=8", "model.n_heads=6", "model.ffn_hidden=1536",
       "model.action_ffn_hidden=384", "model.vit_d_model=192", "model.vit_layers=4", "model.vit_heads=4",
       "model.vit_ffn_hidden=768"]
ROWS = ("naive", "kv_cache", "merged_prefill", "action_expert", "fused_unmasking", "asd", "compiled")
NEEDS_CUDA = "needs a CUDA device (run with --device cuda)"


class NaivePlanner:
    """The cached-planner interface without a cache: every action pass recomputes the prompt (Planner.forward
    over the frame's inputs, one copy per action row). Its 'cache' holds no layers, only the rows' count."""

    def __init__(self, planner, inputs):
        self.planner, self.inputs, self.tokenizer = planner, inputs, planner.tokenizer

    def encode_prompt(self, inputs) -> PromptCache:
        return PromptCache((), (), torch.ones(inputs.ego.shape[0], 1, dtype=torch.bool, device=inputs.ego.device))

    def action_logits(self, cache, action_tokens, rows=None):
        if rows is None:
            rows = torch.zeros(action_tokens.shape[0], dtype=torch.long, device=action_tokens.device)
        return self.planner(self.inputs.select(rows), action_tokens)


def interleaved_ms(frames_by_row: dict, frames: int, warmup: int) -> dict[str, np.ndarray]:
    """Wall time per call of each row's frame, the rows taking turns frame by frame (a burst of other work on a
    shared machine then slows every row alike, not one), the device synchronised around each call (CUDA runs
    asynchronously)."""
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    for _ in range(warmup):
        for fn in frames_by_row.values():
            fn()
    out: dict[str, list[float]] = {name: [] for name in frames_by_row}
    for _ in range(frames):
        for name, fn in frames_by_row.items():
            sync()
            start = time.perf_counter()
            fn()
            sync()
            out[name].append(1e3 * (time.perf_counter() - start))
    return {name: np.asarray(ms) for name, ms in out.items()}


def timed_ms(fn, frames: int, warmup: int) -> np.ndarray:
    return interleaved_ms({"": fn}, frames, warmup)[""]


def stats(ms: np.ndarray) -> dict:
    return {"p50": float(np.median(ms)), "p90": float(np.percentile(ms, 90))}


def asd_row(full: dict, lite_ms: dict, lite_cost: dict) -> dict:
    return {"full_ms": full["full_ms"], "full_cost": full["full_cost"], "lite_ms": lite_ms, "lite_cost": lite_cost,
            "average_ms": {"p50": (full["full_ms"]["p50"] + lite_ms["p50"]) / 2}}


def compiled_row(planner, inputs, full_cfg, lite_cfg, carried, reference, asd: dict, frames: int,
                 warmup: int) -> dict:
    """Row 7: row 6's frames through CompiledPlanner. Its cost is row 6's (the same work; the counter does not
    see inside compiled kernels). A compiler failure is this row's result, not the end of the benchmark."""
    try:
        compiled = CompiledPlanner(planner)

        def full() -> Plans:
            return plan_cached(compiled, compiled.encode_prompt_with_goal(inputs), full_cfg)

        def lite() -> None:
            lite_plan(compiled, compiled.encode_prompt(inputs), carried, lite_cfg)

        warm = max(warmup, 3)  # the first runs capture, then record the CUDA graphs
        full_ms, lite_ms = stats(timed_ms(full, max(frames, 1), warm)), stats(timed_ms(lite, max(frames, 1), warm))
        same = bool(torch.equal(full().final_tokens, reference))
    except Exception as e:
        return {"not_run": f"failed: {type(e).__name__}: {(str(e).splitlines() or [''])[0][:200]}"}
    return {**asd_row({"full_ms": full_ms, "full_cost": asd["full_cost"]}, lite_ms, asd["lite_cost"]),
            "identical_to_previous": same}


def camera_reuse(planner, inputs, asd: dict, frames: int, warmup: int) -> dict:
    """What exact reuse of the previous frame's camera work saves a stream: the patch embedding of the t - 0.5 s
    images (the previous frame's t0 images), as a share of row 6's full and lite frames, in time and FLOPs; and
    whether embedding them apart gives the patches embedding all six together gives, bit for bit."""
    patch = planner.camera_encoder.patch
    images = cameras_to_float(inputs.cameras, planner.pos_emb.dtype)  # (B, 2 frames, 3 cameras, 3, H, W)
    with torch.no_grad():
        together = patch(images.flatten(0, 2)).unflatten(0, images.shape[:3])[:, 0].flatten(0, 1)
        embed = lambda: patch(images[:, 0].flatten(0, 1))
        apart, cost, _ = counted(embed)
        ms = stats(timed_ms(embed, max(frames, 5), max(warmup, 1)))
    gflop = cost.flops / 1e9
    return {"patch_embedding_ms": ms, "patch_embedding_gflop": gflop,
            **{f"share_of_{kind}_ms": ms["p50"] / asd[f"{kind}_ms"]["p50"] for kind in ("full", "lite")},
            **{f"share_of_{kind}_flops": gflop / asd[f"{kind}_cost"]["gflop"] for kind in ("full", "lite")},
            "bit_identical": bool(torch.equal(apart, together))}


def bench_model(overrides: list[str], frames: int, warmup: int, device: torch.device) -> dict:
    base = load_config(overrides)
    torch.manual_seed(0)
    expert = build_planner(base).eval().to(device)
    torch.manual_seed(0)
    shared = build_planner(load_config([*overrides, "model.shared_ffn=true"])).eval().to(device)
    inputs = example_inputs(expert, 1).to(device)
    result = {"parameters": parameter_counts(expert)["total"],
              "parameters_shared_ffn": parameter_counts(shared)["total"], "frames": frames, "warmup": warmup}
    cuda = device.type == "cuda"
    for n_goals in (1, 6):
        decode = dataclasses.replace(base.decode, n_goals=n_goals, greedy=True)
        naive = NaivePlanner(shared, inputs)
        ways = {
            "naive": (lambda: plan_cached(naive, naive.encode_prompt(inputs), decode), shared),
            "kv_cache": (lambda: plan_cached(shared, shared.encode_prompt(inputs), decode), shared),
            "merged_prefill": (lambda: plan_cached(shared, shared.encode_prompt_with_goal(inputs), decode), shared),
            "action_expert": (lambda: plan_cached(expert, expert.encode_prompt_with_goal(inputs), decode), expert),
        }
        # on a GPU rows 5-7 unmask with the kernel, full and lite frames alike
        best_cfg = dataclasses.replace(decode, unmask_kernel=UnmaskKernel.triton) if cuda else decode
        lite_cfg = dataclasses.replace(best_cfg, schedule=Schedule.asd)
        if cuda:
            ways["fused_unmasking"] = (lambda: plan_cached(expert, expert.encode_prompt_with_goal(inputs), best_cfg),
                                       expert)
        rows, reference, counted_ms = {}, {}, {}
        with torch.no_grad():
            for name, (frame, model) in ways.items():
                plans, cost, counted_ms[name] = counted(frame)
                key = "shared" if model is shared else "expert"
                same = bool(torch.equal(plans.final_tokens, reference[key])) if key in reference else None
                reference.setdefault(key, plans.final_tokens)
                rows[name] = {"full_cost": cost.as_dict(), "identical_to_previous": same}
            if not cuda:
                rows["fused_unmasking"] = {"not_run": f"the kernel {NEEDS_CUDA}"}
            carried = expert.tokenizer.to_poses(reference["expert"].reshape(-1, 16)[:1])[:, 1:, :2]  # a previous plan
            lite = lambda: lite_plan(expert, expert.encode_prompt(inputs), carried, lite_cfg)
            _, lite_cost, counted_ms["lite"] = counted(lite)
            frames_by_row = {name: frame for name, (frame, _) in ways.items()} | {"lite": lite}
            ms = ({name: stats(v) for name, v in interleaved_ms(frames_by_row, frames, warmup).items()} if frames
                  else {name: stats(np.asarray([v])) for name, v in counted_ms.items()})
            for name in ways:
                rows[name]["full_ms"] = ms[name]
            lite_ms, lite_cost = ms["lite"], lite_cost.as_dict()
            best = rows["fused_unmasking"] if cuda else rows["action_expert"]
            rows["asd"] = asd_row(best, lite_ms, lite_cost)
            rows["compiled"] = (compiled_row(expert, inputs, best_cfg, lite_cfg, carried, reference["expert"],
                                             rows["asd"], frames, warmup)
                                if cuda else {"not_run": f"CUDA graphs: {NEEDS_CUDA}"})
            result[f"camera_reuse_n_goals_{n_goals}"] = camera_reuse(expert, inputs, rows["asd"], frames, warmup)
        naive_ms = rows["naive"]["full_ms"]["p50"]
        for row in rows.values():
            if "full_ms" in row:
                row["speedup_over_naive"] = naive_ms / row.get("average_ms", row["full_ms"])["p50"]
        result[f"n_goals_{n_goals}"] = rows
    return result


def _pair(row: dict, fmt, key: str) -> str:
    """A row's full-frame figure, and its lite frame's after a slash where it has one."""
    full = fmt(row["full_cost"][key])
    return f"{full} / {fmt(row['lite_cost'][key])}" if "lite_cost" in row else full


def markdown(report: dict) -> str:
    m, name = report["machine"], report["model"]
    timing = ("one frame per row, the counted run itself" if report["frames"] == 0 else
              f"p50 of {report['frames']} frames after {report['warmup']} warm-up")
    lines = [f"`{name}`, {report['parameters'] / 1e6:.1f}M parameters (rows 1-3, shared FFN: "
             f"{report['parameters_shared_ffn'] / 1e6:.1f}M), fp32, measured by `benchmarks/bench_stack.py` on "
             f"{report['device_name']}, {report['threads']} torch thread(s), 1-min load "
             f"{m['load_avg_1min_at_start']:.1f} at the start and {m['load_avg_1min_at_end']:.1f} at the end; "
             f"ms per frame ({timing}), random weights.",
             "", "| N_g | Row | full | lite | average | × naive | plans identical to the row above |",
             "|---:|---|---:|---:|---:|---:|---|"]
    for n in (1, 6):
        for row_name in ROWS:
            row = report[f"n_goals_{n}"][row_name]
            if "not_run" in row:
                lines.append(f"| {n} | {row_name} | - | - | - | - | not run: {row['not_run']} |")
                continue
            lite = f"{row['lite_ms']['p50']:.1f}" if "lite_ms" in row else "-"
            avg = row.get("average_ms", row["full_ms"])["p50"]
            same = {True: "yes", False: "NO", None: "-"}[row.get("identical_to_previous")]
            lines.append(f"| {n} | {row_name} | {row['full_ms']['p50']:.1f} | {lite} | {avg:.1f} | "
                         f"{row['speedup_over_naive']:.1f} | {same} |")
    h100, thor = (f"roofline_ms_{a.name}" for a in ACCELERATORS)
    lines += ["", "Work per frame, counted (full frame / lite frame where the row has one), and the roofline "
              "estimate at bf16 (an estimate, not a measurement: launches and the host not counted):", "",
              f"| N_g | Row | GFLOP | GB moved by the products (bf16) | aten ops | {ACCELERATORS[0].name} est. ms | "
              f"{ACCELERATORS[1].name} est. ms |", "|---:|---|---:|---:|---:|---:|---:|"]
    for n in (1, 6):
        for row_name in ROWS:
            row = report[f"n_goals_{n}"][row_name]
            if "full_cost" in row:
                lines.append(f"| {n} | {row_name} | {_pair(row, '{:.3g}'.format, 'gflop')} | "
                             f"{_pair(row, '{:.3g}'.format, 'gbytes_bf16')} | {_pair(row, str, 'aten_ops')} | "
                             f"{_pair(row, '{:.3g}'.format, h100)} | {_pair(row, '{:.3g}'.format, thor)} |")
    lines += ["", "Exact reuse of the previous frame's camera work (the patch embedding of the t − 0.5 s images), "
              "as a share of row 6's frames:", "",
              "| N_g | patch embedding ms | GFLOP | share of a full frame: time, FLOPs | share of a lite frame: time, "
              "FLOPs | bit-identical embedded apart |", "|---:|---:|---:|---:|---:|---|"]
    for n in (1, 6):
        r = report[f"camera_reuse_n_goals_{n}"]
        lines.append(f"| {n} | {r['patch_embedding_ms']['p50']:.2f} | {r['patch_embedding_gflop']:.3g} | "
                     f"{r['share_of_full_ms']:.2%}, {r['share_of_full_flops']:.2%} | {r['share_of_lite_ms']:.2%}, "
                     f"{r['share_of_lite_flops']:.2%} | {'yes' if r['bit_identical'] else 'NO'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=20, help="timed frames per row")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--device", default="cpu", help="cpu | cuda")
    parser.add_argument("--models", default="tiny,mid", help="comma-separated: tiny, mid, paper (one frame a row)")
    parser.add_argument("overrides", nargs="*", help="config overrides, key=value")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{os.cpu_count()} CPUs"
    sizes = {"tiny": ([], args.frames, args.warmup), "mid": (MID, max(5, args.frames // 4), 1),
             "paper": (["model.size=paper"], 0, 0)}
    for name in args.models.split(","):
        overrides, frames, warmup = sizes[name]
        load_at_start = os.getloadavg()[0]
        try:
            result = bench_model([*args.overrides, *overrides], frames, warmup, device)
        except Exception:
            result = {"failed": traceback.format_exc(limit=4)}
        report = {"model": name, **result, "threads": args.threads, "device": str(device),
                  "device_name": device_name, "machine": machine_record(load_at_start),
                  "accelerators": [dataclasses.asdict(a) for a in ACCELERATORS]}
        out = OUT / f"stack_{device.type}_{name}.json"
        atomic_write_json(out, report)
        body = (markdown(report) if "failed" not in result else
                f"`{name}` failed on {device_name}:\n\n```\n{result['failed'].strip()}\n```")
        section = f"stack_{device.type}_{name}"
        atomic_write_bytes(DOC, with_section(DOC.read_text(), body, section, str(DOC)).encode())
        print(body)
        print(f"-> {out.relative_to(REPO)}, {DOC.relative_to(REPO)}", flush=True)


if __name__ == "__main__":
    main()
