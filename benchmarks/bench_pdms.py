"""PDMS throughput: candidate trajectories scored per second, in groups of 6 per scene, simulation included.

Scenes: synthetic 3-lane roads with 40 objects (moving and parked vehicles, cones), ego at 12 m/s.
Candidates: RL-like spreads around constant velocity (speed scaled 0.4 ... 1.3, lateral drifts and lane
changes), 6 per scene. Measured on one process:
- per_call: `Scorer.score(sample, group)` one group at a time, scene already prepared (the RL reward case);
- batched: `Scorer.score_batch(groups)`, one simulation for all groups' candidates, then each scene;
- pdm_closed_ms: `Scorer.prepare(sample)` on a fresh cache: Sample -> scene, PDM-Closed's 15 proposals
  (IDM, simulation, scoring), the reference rollout; once per scene.
Then a larger workload on 1 and 2 processes (wall clock, each scene's preparation included): end to end
through `score_many` (the 2-process run pays for spawning its workers), and steady state with a
`ScoringPool` started beforehand.

Run: .venv/bin/python benchmarks/bench_pdms.py  -> prints and writes outputs/benchmarks/pdms.json
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from pipeline.io import atomic_write_json
from pipeline.pdms import Scorer, ScoringPool, constant_velocity_trajectory, score_many
from pipeline.pdms.synthetic import busy_road

GROUP = 6
OUT = Path(__file__).resolve().parent.parent / "outputs" / "benchmarks" / "pdms.json"


def candidate_groups(sample, rng: np.random.Generator, groups: int) -> list[np.ndarray]:
    base = constant_velocity_trajectory(sample)
    s = np.linspace(0, 1, 8)
    out = []
    for _ in range(groups):
        plans = np.repeat(base[None], GROUP, 0)
        plans[:, :, 0] *= rng.uniform(0.4, 1.3, (GROUP, 1))
        lateral = rng.choice([0.0, 3.5, -3.5], GROUP, p=[0.6, 0.2, 0.2])[:, None] * np.clip(s * 1.6, 0, 1)
        plans[:, :, 1] = lateral + rng.normal(0, 0.4, (GROUP, 1)) * s
        plans[:, :, 2] = np.gradient(plans[:, :, 1], axis=1) / np.maximum(np.gradient(plans[:, :, 0], axis=1), 0.5)
        out.append(plans)
    return out


def timed(fn, repeats: int = 5) -> tuple[float, float]:
    """Best (wall, cpu) seconds of `repeats` runs (the best is the least disturbed by other load)."""
    best_wall, best_cpu = np.inf, np.inf
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        best_wall, best_cpu = min(best_wall, time.perf_counter() - w), min(best_cpu, time.process_time() - c)
    return best_wall, best_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--groups", type=int, default=10, help="groups of 6 per scene for the 1-process figures")
    parser.add_argument("--many-groups", type=int, default=25, help="groups per scene for the score_many workload")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    samples = [busy_road(seed) for seed in range(args.scenes)]
    items = [(s, g) for s in samples for g in candidate_groups(s, rng, args.groups)]
    n_traj = len(items) * GROUP

    prep_wall, prep_cpu = [], []
    for s in samples:
        w, c = timed(lambda s=s: Scorer().prepare(s), repeats=1)
        prep_wall.append(w)
        prep_cpu.append(c)
    scorer = Scorer()
    for s in samples:
        scorer.prepare(s)
    call_wall, call_cpu = timed(lambda: [scorer.score(s, g) for s, g in items])
    batch_wall, batch_cpu = timed(lambda: scorer.score_batch(items))

    # Every run gets scenes of its own, so each starts with cold scene caches (PDM-Closed included).
    runs = iter(range(1, 100))

    def workload() -> list:
        r = next(runs)
        return [(s, g) for s in (busy_road(1000 * r + k) for k in range(args.scenes))
                for g in candidate_groups(s, rng, args.many_groups)]

    n_many = args.scenes * args.many_groups
    one_wall = min(timed(lambda w=workload(): score_many(w, processes=1), repeats=1)[0]  # noqa: B008 (a fresh one)
                   for _ in range(2))
    two_wall, _ = timed(lambda w=workload(): score_many(w, processes=2), repeats=1)  # noqa: B008
    with ScoringPool(2) as pool:
        pool.score_many(items[:4])  # workers started, imports done; these scenes are not timed below
        warm_two_wall = min(timed(lambda w=workload(): pool.score_many(w), repeats=1)[0]  # noqa: B008
                            for _ in range(2))

    result = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "load_average_1m": os.getloadavg()[0], "python": platform.python_version()},
        "workload": {"scenes": args.scenes, "objects_per_scene": 40, "group_size": GROUP,
                     "groups_timed": len(items), "trajectories_timed": n_traj},
        "per_call": {"trajectories_per_s_cpu": n_traj / call_cpu, "trajectories_per_s_wall": n_traj / call_wall,
                     "ms_per_group_cpu": 1e3 * call_cpu / len(items)},
        "batched": {"trajectories_per_s_cpu": n_traj / batch_cpu, "trajectories_per_s_wall": n_traj / batch_wall,
                    "ms_per_group_cpu": 1e3 * batch_cpu / len(items)},
        "pdm_closed_ms_per_scene": {"cpu_mean": 1e3 * float(np.mean(prep_cpu)),
                                    "wall_mean": 1e3 * float(np.mean(prep_wall))},
        "score_many": {"items": n_many, "trajectories": n_many * GROUP, "wall_s_1_process": one_wall,
                       "wall_s_2_processes_with_startup": two_wall, "speedup_1_to_2_with_startup": one_wall / two_wall,
                       "wall_s_2_processes_warm_pool": warm_two_wall, "speedup_1_to_2_warm": one_wall / warm_two_wall},
    }
    atomic_write_json(args.out, result)
    print(f"1 process, groups of {GROUP}: {result['per_call']['trajectories_per_s_cpu']:.0f} traj/s per call "
          f"({result['per_call']['ms_per_group_cpu']:.2f} ms/group CPU), "
          f"{result['batched']['trajectories_per_s_cpu']:.0f} traj/s batched; "
          f"PDM-Closed {result['pdm_closed_ms_per_scene']['cpu_mean']:.1f} ms/scene")
    print(f"{n_many * GROUP} trajectories: 1 process {one_wall:.2f} s; 2 processes {two_wall:.2f} s with worker "
          f"start-up ({one_wall / two_wall:.2f}x), {warm_two_wall:.2f} s on a warm pool "
          f"({one_wall / warm_two_wall:.2f}x); "
          f"load average {result['machine']['load_average_1m']:.1f} on {os.cpu_count()} cores")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
