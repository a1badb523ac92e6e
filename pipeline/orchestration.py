"""The pipeline's DVC stages as Ray tasks: `dvc repro`'s decisions, Ray's scheduling.

    results = run_stages(root, resources=lambda name: {"num_cpus": 1}, targets=["report"])

Stages are taken in dependency order. A stage starts as soon as every stage it depends on is done, as a Ray task
with the resources `resources(name)` asks for; it runs only when DVC says it changed (exactly what `dvc repro`
checks), else it counts as done. Its outputs are removed first and its command runs in the repo root with
DVC_STAGE set, as DVC runs it. Each stage that finishes is recorded at once in dvc.lock and the cache
(`dvc commit` of that stage, in this driver, one at a time), so an interrupted grid keeps its finished cells and
a later `dvc repro` or `dvc status` sees them as done. A failed stage stops the stages that depend on it; the
others go on.

On a cluster, every node must see the repo at the same path (a shared filesystem): the tasks write the stages'
outputs there and this driver hashes them.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Callable, Sequence
from contextlib import chdir
from dataclasses import dataclass
from pathlib import Path

LOG_DIR = Path("outputs") / "logs"  # under the repo root: one <stage>.log per stage run


@dataclass(frozen=True)
class Outcome:
    stage: str
    status: str  # "ran", "unchanged", "failed", "blocked" (a stage it depends on failed)
    seconds: float = 0.0
    detail: str = ""  # a failure's last output lines, or the failed stage that blocked it


def stage_order(root: str | Path, targets: Sequence[str] = ()) -> list[tuple[str, tuple[str, ...]]]:
    """(stage, the stages it depends on) for `targets` and everything they depend on (all stages when empty),
    in an order where every stage comes after those it depends on."""
    import networkx as nx
    from dvc.repo import Repo

    with chdir(root), Repo(str(root)) as repo:
        graph = repo.index.graph  # an edge points from a stage to one it depends on
        nodes = set(graph.nodes)
        if targets:
            wanted = {s for t in targets for s in repo.stage.collect(t)}
            nodes = set().union(*({s, *nx.descendants(graph, s)} for s in wanted))
        sub = graph.subgraph(nodes)
        order = list(reversed(list(nx.topological_sort(sub))))
        return [(s.addressing, tuple(d.addressing for d in sub.successors(s))) for s in order]


def _changed(root: str | Path, stage: str) -> bool:
    from dvc.repo import Repo

    with chdir(root), Repo(str(root)) as repo, repo.lock:
        (found,) = repo.stage.collect(stage)
        return found.changed()


def _prepare(root: str | Path, stage: str) -> str:
    """Remove the stage's outputs, as `dvc repro` does before running it; -> its command."""
    from dvc.repo import Repo

    with chdir(root), Repo(str(root)) as repo, repo.lock:
        (found,) = repo.stage.collect(stage)
        found.remove_outs(ignore_remove=False, force=False)
        return found.cmd


def _record(root: str | Path, stage: str) -> None:
    from dvc.repo import Repo

    with chdir(root), Repo(str(root)) as repo:
        repo.commit(stage, force=True)


def _check_fits(requests: list[tuple[str, dict]], cluster: dict) -> None:
    """A task asking for more than the whole cluster has would wait forever: refuse it before anything runs."""
    names = {"num_cpus": "CPU", "num_gpus": "GPU"}
    for stage, request in requests:
        for key, resource in names.items():
            if request.get(key, 0) > cluster.get(resource, 0):
                raise ValueError(f"stage {stage}: asks for {request[key]:g} {resource}s, the Ray cluster has "
                                 f"{cluster.get(resource, 0):g} (grid.cpus, grid.gpus; an rl stage adds "
                                 "rl.reward_workers x rl.reward_worker_cpus)")


def run_command(root: str, stage: str, cmd: str) -> tuple[int, str]:
    """A stage's command in the repo root, its output to outputs/logs/<stage>.log; -> exit status, output tail."""
    log = Path(root) / LOG_DIR / f"{stage.replace('/', '_')}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    # RAY_ADDRESS=local: a stage that uses Ray itself (rl's reward workers) starts its own instance on this node,
    # within the CPUs its task reserved, rather than asking the cluster for more while its task holds them
    env = {**os.environ, "DVC_STAGE": stage, "DVC_ROOT": root, "RAY_ADDRESS": "local"}
    with open(log, "wb") as out:
        status = subprocess.run(cmd, shell=True, cwd=root, env=env, stdout=out, stderr=subprocess.STDOUT).returncode
    tail = log.read_text(errors="replace").splitlines()[-5:]
    return status, "\n".join(tail)


def run_stages(root: str | Path, resources: Callable[[str], dict], targets: Sequence[str] = (),
               on_outcome: Callable[[Outcome], None] | None = None) -> list[Outcome]:
    """Run the changed stages of `targets` (all when empty) as Ray tasks on the connected Ray; -> each stage's
    outcome in the order they ended. Call pipeline.ray_runtime.connect() first."""
    import ray

    root = str(Path(root).resolve())
    order = stage_order(root, targets)
    _check_fits([(stage, resources(stage)) for stage, _ in order], ray.cluster_resources())
    task = ray.remote(run_command)
    done, failed, outcomes = set(), {}, []
    running: dict[ray.ObjectRef, tuple[str, float]] = {}

    def finish(outcome: Outcome) -> None:
        outcomes.append(outcome)
        if on_outcome is not None:
            on_outcome(outcome)

    while len(done) + len(failed) < len(order):
        for stage, needs in order:
            if stage in done or stage in failed or any(r[0] == stage for r in running.values()):
                continue
            blocked = [n for n in needs if n in failed]
            if blocked:
                failed[stage] = blocked[0]
                finish(Outcome(stage, "blocked", detail=blocked[0]))
            elif all(n in done for n in needs):
                if not _changed(root, stage):
                    done.add(stage)
                    finish(Outcome(stage, "unchanged"))
                    continue
                cmd = _prepare(root, stage)
                running[task.options(**resources(stage)).remote(root, stage, cmd)] = (stage, time.perf_counter())
        if not running:
            continue  # only skips and blocks this pass: the next one sees their dependents
        (ref,), _ = ray.wait(list(running), num_returns=1)
        stage, start = running.pop(ref)
        status, tail = ray.get(ref)
        if status == 0:
            _record(root, stage)
            done.add(stage)
            finish(Outcome(stage, "ran", time.perf_counter() - start))
        else:
            failed[stage] = stage
            finish(Outcome(stage, "failed", time.perf_counter() - start, f"exit status {status}:\n{tail}"))
    return outcomes

