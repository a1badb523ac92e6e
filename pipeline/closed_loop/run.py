"""The closed-loop experiment: every driver through every held-out episode, each episode scored, a few drawn as
frame strips, and the ASD lite frames' open-loop cost on the same checkpoints for comparison; in worker processes,
an episode or a checkpoint's open-loop cost per task."""

from __future__ import annotations

import dataclasses
import functools
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass

import numpy as np
import torch

from data_prep import shards
from data_prep.highway_env import Episode, record_episode, work_units
from pipeline.closed_loop.drivers import Driver, IDMExpert, PDMClosed, TokenPlanner, decode_for, planner_name
from pipeline.closed_loop.episodes import EpisodeRun, run_episode
from pipeline.closed_loop.metrics import EpisodeScore, score_episode
from pipeline.closed_loop.report import driver_label, png, strip_figure
from pipeline.config import LITE, Config, Schedule
from pipeline.devices import resolve_device
from pipeline.evaluation.bootstrap import ClusterBootstrap
from pipeline.evaluation.evaluate import evaluate
from pipeline.model.checkpoint import load_planner
from pipeline.model.planner import Planner
from pipeline.pdms.scorer import Scorer
from pipeline.scene import Sample


def held_out_episodes(cfg: Config) -> list[Episode]:
    """The data's test episodes (data.highway_env), the last closed_loop.episodes_per_env of each environment."""
    test = [u for u in work_units(cfg) if u.split == "test"]
    n = cfg.closed_loop.episodes_per_env
    if n:
        test = [u for u in test if u.index >= cfg.data.highway_env.episodes_per_env - n]
    if not test:
        raise ValueError("data.highway_env: no test episodes to drive (test_episodes_per_env is 0)")
    return test


@functools.cache
def cached_planner(checkpoint: str, device: str) -> Planner:
    planner, _ = load_planner(checkpoint, map_location=device)
    return planner


def make_drivers(cfg: Config) -> list[Driver]:
    """The IDM expert (first: the progress reference), PDM-Closed, then each checkpoint under each schedule with
    and without AutoEdit."""
    cl = cfg.closed_loop
    device = str(resolve_device(cl.device, "closed_loop.device"))
    drivers: list[Driver] = [IDMExpert(), PDMClosed(cfg)]
    for label, checkpoint in zip(cl.labels, cl.checkpoints):
        planner = cached_planner(checkpoint, device)
        for schedule in cl.schedules:
            for autoedit in cl.autoedit:
                drivers.append(TokenPlanner(planner, decode_for(cfg.decode, Schedule(schedule), autoedit),
                                            planner_name(label, Schedule(schedule), autoedit)))
    return drivers


@dataclass(frozen=True)
class EpisodeResult:
    scores: list[EpisodeScore]  # one per (traffic, driver)
    strips: dict[str, bytes]  # file name -> PNG


def strip_of(run: EpisodeRun, frames: int, front: int) -> bytes:
    """`frames` planning frames spread over the run, as a strip figure."""
    ks = sorted(run.samples)
    picked = [ks[i] for i in np.unique(np.linspace(0, len(ks) - 1, min(frames, len(ks))).round().astype(int))]
    plans = [run.plans[k].poses if k in run.plans else None for k in picked]
    title = f"{run.key}, {driver_label(run.driver)}, {run.traffic.value} traffic"
    if run.error:
        title += f" (failed: {run.error})"
    return png(strip_figure([run.samples[k] for k in picked], plans, front, title))


def drive_episode(episode: Episode, cfg: Config, strip: bool) -> EpisodeResult:
    """Every driver through one episode under every traffic setting, scored; the first planner's runs drawn when
    `strip`."""
    _set_threads(cfg)
    expert_recording = record_episode(episode, cfg.data.highway_env)
    drivers, scorer = make_drivers(cfg), Scorer(cfg.pdms)
    front = int(np.argmin(np.abs(cfg.data.render.camera_yaws_deg)))
    scores, strips = [], {}
    for traffic in cfg.closed_loop.traffic:
        expert_run = None
        for i, driver in enumerate(drivers):
            drawn = strip and i == 2
            run = run_episode(episode, driver, traffic, expert_recording, cfg.data.render, keep_cameras=drawn)
            expert_run = expert_run or run
            scores.append(score_episode(run, expert_run, scorer))
            if drawn and run.samples:
                name = f"strip_{episode.env_id}_{episode.index:04d}_{traffic.value}.png"
                strips[name] = strip_of(run, cfg.closed_loop.strip_frames, front)
    return EpisodeResult(scores, strips)


def checkpoint_open_loop_cost(checkpoint: str, cfg: Config) -> dict | None:
    """open_loop_asd_cost of one checkpoint on the test split's samples (read here: a worker's own)."""
    _set_threads(cfg)
    cl = cfg.closed_loop
    planner = cached_planner(checkpoint, str(resolve_device(cl.device, "closed_loop.device")))
    samples = list(shards.read_samples(cfg.data.out, "test"))
    return open_loop_asd_cost(planner, samples, cfg, cl.bootstrap_resamples, cl.seed)


@dataclass(frozen=True)
class Outcome:
    episodes: list[EpisodeResult]  # one per held-out episode, in order
    open_loop: dict[str, dict]  # checkpoint label (upper case) -> its open-loop ASD cost (closed_loop.open_loop)


def experiment_tasks(cfg: Config) -> list[Callable[[], object]]:
    """The experiment as tasks: drive_episode for each held-out episode, then (closed_loop.open_loop) each
    checkpoint's open-loop cost. The open-loop tasks are the shorter ones; last in the queue, they fill the workers
    that finished their episodes while another episode is still being driven."""
    cl = cfg.closed_loop
    strips = set(range(cl.strips))
    tasks: list[Callable[[], object]] = [functools.partial(drive_episode, e, cfg, i in strips)
                                         for i, e in enumerate(held_out_episodes(cfg))]
    if cl.open_loop:
        tasks += [functools.partial(checkpoint_open_loop_cost, c, cfg) for c in cl.checkpoints]
    return tasks


def run_experiment(cfg: Config, tasks: Sequence[Callable[[], object]],
                   progress: Callable[[], None] | None = None) -> Outcome:
    """`tasks` (experiment_tasks(cfg)) in closed_loop.processes worker processes; `progress` is called as each task
    ends."""
    cl = cfg.closed_loop
    done = run_tasks(tasks, cl.processes, progress)
    labels = cl.labels if cl.open_loop else []
    episodes, costs = done[:len(done) - len(labels)], done[len(done) - len(labels):]
    return Outcome(episodes, {label.upper(): c for label, c in zip(labels, costs, strict=True) if c is not None})


def run_tasks(tasks: Sequence[Callable[[], object]], processes: int,
              progress: Callable[[], None] | None = None) -> list:
    """Each task's result, in the tasks' order, run in `processes` spawned worker processes taking the next task as
    they come free (0 or 1: in this process)."""
    if processes <= 1:
        results = []
        for task in tasks:
            results.append(task())
            if progress:
                progress()
        return results
    context = multiprocessing.get_context("spawn")  # no forked torch or highway-env state in the workers
    with ProcessPoolExecutor(processes, mp_context=context, initializer=_worker_init) as pool:
        futures = [pool.submit(task) for task in tasks]
        if progress:
            for _ in as_completed(futures):
                progress()
        return [f.result() for f in futures]


def _set_threads(cfg: Config) -> None:
    if cfg.closed_loop.torch_threads:
        torch.set_num_threads(cfg.closed_loop.torch_threads)


def _worker_init() -> None:
    torch.set_num_threads(1)


def open_loop_asd_cost(planner: Planner, samples: Sequence[Sample], cfg: Config, resamples: int,
                       seed: int) -> dict | None:
    """The ASD lite frames' open-loop cost on logged samples: their post-AutoEdit PDMS under decode.schedule=asd
    minus the full-frame plan's on the same frames (one goal), mean x100 with a 95% interval over egos."""
    one = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, best_of=1, figures=0))
    runs = {s: evaluate(planner, samples, dataclasses.replace(one, decode=decode_for(cfg.decode, s, True)))
            for s in (Schedule.draft_edit, Schedule.asd)}
    full, asd = runs[Schedule.draft_edit], runs[Schedule.asd]
    lite = [i for i, kind in enumerate(asd.frames) if kind == LITE]
    if not lite:
        return None
    diff = [asd.rows[i]["autoedit"]["pdms"] - full.rows[i]["autoedit"]["pdms"] for i in lite]
    out = ClusterBootstrap([asd.groups[i] for i in lite], max(resamples, 1), seed).mean(diff).as_dict(100.0)
    return {**out, "frames": len(lite)}
