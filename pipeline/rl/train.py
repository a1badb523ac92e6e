"""The RL stage: composed-rollout policy optimisation of an SFT planner against PDMS (paper §3.4, §4.4).

One step:
1. rollouts: rl.scenes_per_step train scenes, G = rl.n_goals x rl.drafts_per_goal sampled composed rollouts
   each (pipeline.rl.rollout), with the current policy as pi_old: in the trainer's process (rl.rollout_workers=0),
   or by rl.rollout_workers Ray actors (pipeline.rl.rollout_pool.RolloutPool) that hold copies of the policy,
   get the trainer's weights through the object store once per step and sample an even share of the scenes each;
2. rewards: the PDMS of each final post-edit trajectory from the reward workers (RewardPool), awaited in a
   background thread while the frozen reference (the SFT checkpoint) scores the same transitions;
3. advantages, then rl.inner_steps AdamW updates of eq. 2 (pipeline.rl.objective) on the batch. pi_old's
   log-probabilities are the first update's own, detached, so that pass runs at ratio exactly 1.

Advantages: rl.baseline=group is eq. 16 for every transition, A_g = R_g - group mean. The default,
rl.baseline=goal (with rl.credit_goal, the decision as transition 0), gives the goal step A = its goal's mean
reward - the group mean and the drafting and AutoEdit steps A = R_g - the mean of their goal's drafts. Measured on
NGSIM with the tiny planner, nearly all of a group's reward spread is between goals (drafts of one goal score
alike), so eq. 16 puts the goal's merit on drafting tokens that cannot change it: the drafter for worse goals is
pushed away from coherent drafts, and greedy PDMS fell on the very scenes trained on; the goal-conditioned
baseline (unbiased: a baseline may depend on what was decided before) raised it.

The policy stays in eval mode (no dropout): pi_theta is then the very function the rollouts were drawn from.
Scene order is a function of (rl.seed, k); scene i of step k is sampled alone from a generator of (rl.seed, k, i)
(pipeline.rl.rollout.scene_plans), so the rollouts, and all that follows from them, are the same whether the
trainer or any number of rollout workers sample them (bit for bit where both compute the same floats: on CPU, as
in the tests). The checkpoint holds the weights, the optimizer and the step history, so a resumed run continues
the same sequence. Before the first step and after the last, the first rl.eval_samples test scenes are planned
greedily and scored by the evaluation stage's code.

    python -m stages.rl [key=value ...]       (or stages.rl.main(argv), which cluster/rl_entry.py calls)

Writes rl.out/last.ckpt (a planner checkpoint that pipeline.model.checkpoint.load_planner and
stages.evaluate read), rl.out/metrics.json and rl.out/steps.csv; logs params, per-step metrics and both test
evaluations to MLflow.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import dataclasses
import io
import itertools
import math
import os
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from tqdm import tqdm

from data_prep import shards
from data_prep.stream import endless_samples
from pipeline.config import Config, flat_params, to_dict
from pipeline.devices import resolve_device
from pipeline.evaluation.evaluate import evaluate
from pipeline.io import atomic_write_bytes, atomic_write_json
from pipeline.model.checkpoint import load_planner, read_checkpoint
from pipeline.model.planner import Planner
from pipeline.rl.objective import (
    GOAL_PHASE,
    TRANSITION_PHASES,
    clipped_objective,
    credited_transitions,
    goal_conditioned_advantages,
    group_advantages,
)
from pipeline.rl.rollout import Rollouts, rollout_decode_config, sample_rollouts, transition_log_probs
from pipeline.scene import Sample
from pipeline.training.checkpoint import RL_RUN_INFO, RUN_INFO, folder_record, resume_checkpoint, run_info, start_fresh

RL_STATE = "rl_state"
CHECKPOINT = "last.ckpt"
# Settings that decide what a step computes: a resumed run must share them (rl.steps may grow).
RESUME_KEYS = ("data.out", "decode", "rl.n_goals", "rl.drafts_per_goal", "rl.temperature", "rl.scenes_per_step",
               "rl.seed", "rl.shuffle_buffer", "rl.credit_edit", "rl.credit_goal", "rl.edit_credit", "rl.baseline",
               "rl.clip_eps", "rl.lambda_kl", "rl.inner_steps", "rl.lr", "rl.weight_decay", "rl.grad_clip")
BASELINES = ("group", "goal")
CURVE_COLUMNS = ("step", "reward_mean", "reward_group_std", "kl", "clip_fraction", "edit_tokens",
                 "credit_share_edit")


class RewardSource(Protocol):
    """What the trainer asks for rewards: RewardPool, or any object with the same `score`."""

    def score(self, batch: list[tuple[Sample, np.ndarray]]) -> list[dict[str, np.ndarray]]: ...


class RolloutSource(Protocol):
    """What the trainer asks for a step's rollouts: InProcessRollouts or a RolloutPool (the same rollouts)."""

    def sample(self, policy: Planner, samples: Sequence[Sample], step: int) -> Rollouts: ...


@dataclasses.dataclass(frozen=True)
class InProcessRollouts:
    """The rollouts sampled by the trainer's own process."""

    cfg: Config

    def sample(self, policy: Planner, samples: Sequence[Sample], step: int) -> Rollouts:
        return sample_rollouts(policy, samples, self.cfg, step)


@contextlib.contextmanager
def rollout_source(cfg: Config) -> Iterator[RolloutSource]:
    """InProcessRollouts with rl.rollout_workers=0, else a RolloutPool of that many Ray actors, closed on exit.
    cfg's model and tokens must be the policy's."""
    if cfg.rl.rollout_workers == 0:
        yield InProcessRollouts(cfg)
        return
    from pipeline.rl.rollout_pool import RolloutPool

    with RolloutPool(cfg) as pool:
        yield pool


# --- data ------------------------------------------------------------------------------------------------------


def train_scenes(location: str, seed: int, shuffle_buffer: int, skip: int = 0) -> Iterator[Sample]:
    """The train split as an endless shuffled stream (each pass a new epoch order), after `skip` samples."""
    return endless_samples(location, "train", shuffle_buffer=shuffle_buffer, seed=seed, skip=skip)


# --- one step --------------------------------------------------------------------------------------------------


def rewards_of(results: list[dict[str, np.ndarray]], rollouts: Rollouts) -> dict[str, np.ndarray]:
    """The reward source's answers -> (B, G) arrays per score key; "pdms" is the reward."""
    if len(results) != rollouts.n_scenes or any("pdms" not in r for r in results):
        raise ValueError(f"rewards: expected one dict with a 'pdms' array per scene ({rollouts.n_scenes}), got "
                         f"{len(results)} with keys {sorted({k for r in results for k in r})}")
    keys = set.intersection(*(set(r) for r in results))
    return {k: np.stack([np.asarray(r[k], dtype=np.float64) for r in results]) for k in sorted(keys)}


def rl_step(policy: Planner, reference: Planner | None, optimizer: torch.optim.Optimizer, samples: list[Sample],
            step: int, cfg: Config, sampler: RolloutSource, rewards: RewardSource,
            background: concurrent.futures.Executor) -> dict[str, float]:
    """Step `step` (0-based): rollouts, rewards, inner_steps updates; -> the step's metrics, with the wall time of
    each phase (time_rollout_s: sampling and handing the rewards their batch; time_reward_wait_s: the rewards
    still outstanding after the reference pass)."""
    rl = cfg.rl
    t0 = time.perf_counter()
    with torch.no_grad():
        rollouts = sampler.sample(policy, samples, step)
    pending = background.submit(rewards.score, rollouts.reward_batch(policy))
    t1 = time.perf_counter()
    ref_log_prob = None
    if reference is not None:
        with torch.no_grad():
            ref_log_prob = transition_log_probs(reference, rollouts, rl.credit_goal)
    t2 = time.perf_counter()
    scores = rewards_of(pending.result(), rollouts)
    t3 = time.perf_counter()

    record = rollouts.record
    reward = torch.as_tensor(scores["pdms"], dtype=torch.float32, device=record.states.device)
    indicator, phases = rollouts.transitions(rl.credit_goal, rl.edit_credit)
    credit = credited_transitions(indicator, phases, rl.credit_edit)
    advantages = transition_advantages(reward, rollouts, phases, rl.baseline)
    inner = optimise(policy, optimizer, rollouts, advantages, credit, ref_log_prob, cfg)
    t4 = time.perf_counter()

    pdms = scores["pdms"]
    later = inner[1:]  # the first update runs at ratio 1: its clip fraction is 0 by construction
    metrics = {
        "reward_mean": float(pdms.mean()),
        "reward_std": float(pdms.std()),
        "reward_group_std": float(pdms.std(axis=1).mean()),
        "reward_best_of_group": float(pdms.max(axis=1).mean()),
        "reward_zero_spread_share": float((np.ptp(pdms, axis=1) == 0).mean()),
        **{f"reward_{k}": float(v.mean()) for k, v in scores.items() if k != "pdms"},
        "loss": float(np.mean([t["loss"] for t in inner])),
        "policy_loss": float(np.mean([t["policy"] for t in inner])),
        "kl": float(np.mean([t["kl"] for t in inner])),
        "clip_fraction": float(np.mean([t["clip_fraction"] for t in later])) if later else 0.0,
        "ratio_min": min(t["ratio_min"] for t in inner),
        "ratio_max": max(t["ratio_max"] for t in inner),
        "grad_norm": float(np.mean([t["grad_norm"] for t in inner])),
        "credited_tokens": inner[0]["credited"] / record.states.shape[0],
        "edit_tokens": float(rollouts.edit_tokens().float().mean()),
        "edit_decisions": float(rollouts.record.decided[:, rollouts.record.in_phase("edit")].sum((1, 2))
                                .float().mean()),
        **{f"credit_share_{phase}": share for phase, share in credit_shares(advantages, credit, phases).items()},
        "goals_valid": float(rollouts.plans.goals.valid.float().sum(1).mean()),
        "replay_error": inner[0]["replay_error"],
        "time_rollout_s": t1 - t0,
        "time_reference_s": t2 - t1,
        "time_reward_wait_s": t3 - t2,
        "time_update_s": t4 - t3,
        "time_step_s": t4 - t0,
    }
    metrics["reward_wait_share"] = metrics["time_reward_wait_s"] / metrics["time_step_s"]
    return metrics


def credit_shares(advantages: torch.Tensor, credit: torch.Tensor, phases: tuple[str, ...]) -> dict[str, float]:
    """Each transition phase's share of the advantage-weighted credit: sum of |A| over its credited tokens over
    the sum over all (0 for every phase when nothing is credited). Where the editor's share is near 0, RL
    cannot change what AutoEdit does."""
    adv = advantages if advantages.ndim == 2 else advantages[:, None].expand(credit.shape[:2])
    weight = (credit.sum(-1) * adv.abs()).sum(0)  # (S',)
    total = float(weight.sum())
    return {phase: (float(weight[[p == phase for p in phases]].sum()) / total if total > 0 else 0.0)
            for phase in TRANSITION_PHASES}


def transition_advantages(reward: torch.Tensor, rollouts: Rollouts, phases: tuple[str, ...],
                          baseline: str) -> torch.Tensor:
    """(B, G) rewards -> (R,) group advantages (baseline=group), or (R, S') per transition (baseline=goal)."""
    if baseline == "group":
        return group_advantages(reward).flatten()
    goals = rollouts.plans.goals.n_goals
    goal, later = goal_conditioned_advantages(reward.reshape(rollouts.n_scenes, goals, -1))
    is_goal = torch.tensor([p == GOAL_PHASE for p in phases], device=reward.device)
    return torch.where(is_goal[None, :], goal.flatten()[:, None], later.flatten()[:, None])


def optimise(policy: Planner, optimizer: torch.optim.Optimizer, rollouts: Rollouts, advantages: torch.Tensor,
             credit: torch.Tensor, ref_log_prob: torch.Tensor | None, cfg: Config) -> list[dict[str, float]]:
    """rl.inner_steps AdamW steps on eq. 2 over one batch of rollouts; -> each step's objective terms. pi_old's
    log-probabilities are the first pass's own, detached (that pass runs at ratio 1); `replay_error` is how far
    they are from the ones the decoder recorded while sampling (float rounding only)."""
    rl = cfg.rl
    params = [p for p in policy.parameters() if p.requires_grad]
    old_log_prob, inner = None, []
    for _ in range(rl.inner_steps):
        log_prob = transition_log_probs(policy, rollouts, rl.credit_goal)
        if old_log_prob is None:
            old_log_prob = log_prob.detach()
            recorded = rollouts.record.log_probs  # the decoder's steps: the last S transitions
            replay_error = float((old_log_prob[:, -recorded.shape[1]:] - recorded).abs().max())
        terms = clipped_objective(log_prob, old_log_prob, advantages, credit, rl.clip_eps, ref_log_prob,
                                  rl.lambda_kl)
        optimizer.zero_grad(set_to_none=True)
        terms.loss.backward()
        if rl.grad_clip > 0:
            norm = torch.nn.utils.clip_grad_norm_(params, rl.grad_clip)
        else:
            norm = torch.nn.utils.get_total_norm([p.grad for p in params if p.grad is not None])
        optimizer.step()
        inner.append({**terms.detached(), "grad_norm": float(norm), "replay_error": replay_error})
    return inner


# --- test-split evaluation -----------------------------------------------------------------------------------


TEST_DECODES = ("greedy", "sampled")  # how the policy is scored on the test scenes before and after


def test_split_pdms(planner: Planner, cfg: Config) -> dict[str, dict]:
    """The evaluation stage's summary (means x100 per method) on the first rl.eval_samples test scenes (0: all)
    with eval.best_of goals, no figures: greedy, and with rl.eval_sampled also sampled at rl.temperature (what
    the rollouts drew from; eval.seed seeds it). -> decode -> summary."""
    n = cfg.rl.eval_samples
    out = {}
    for decode in TEST_DECODES[:1 + cfg.rl.eval_sampled]:
        samples = itertools.islice(shards.read_samples(cfg.data.out, "test"), n or None)
        sampled = decode == "sampled"
        decoding = dataclasses.replace(cfg.decode, greedy=not sampled,
                                       temperature=cfg.rl.temperature if sampled else cfg.decode.temperature)
        eval_cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, figures=0), decode=decoding)
        out[decode] = evaluate(planner, samples, eval_cfg).summary()
    return out


# --- checkpoints -----------------------------------------------------------------------------------------------


def resume_path(cfg: Config) -> Path | None:
    return resume_checkpoint(cfg.rl.resume, cfg.rl.out, CHECKPOINT, "rl.resume")


def resume_settings(cfg: Config) -> dict:
    flat = flat_params(cfg)
    return {k: v for k, v in flat.items() if any(k == key or k.startswith(key + ".") for key in RESUME_KEYS)}


def check_resumable(saved: dict, cfg: Config, path: Path) -> None:
    current = resume_settings(cfg)
    for key in sorted(set(saved) | set(current)):
        if saved.get(key) != current.get(key):
            raise ValueError(f"{path}: the run was made with {key}={saved.get(key)!r}, this one has "
                             f"{current.get(key)!r}; a resumed run must compute the same steps")


def save_checkpoint(path: Path, policy: Planner, optimizer: torch.optim.Optimizer, config: dict,
                    state: dict, records: dict) -> None:
    """A planner checkpoint in the SFT layout (hyper_parameters.config, state_dict under `model.`), so that
    load_planner and the evaluation stage read it, plus the RL state under `rl_state` and `records`: what it
    trained on (pipeline.training.checkpoint's sft_run and rl_run)."""
    buf = io.BytesIO()
    torch.save({"hyper_parameters": {"config": config},
                "state_dict": {f"model.{k}": v for k, v in policy.state_dict().items()},
                RL_STATE: {**state, "optimizer": optimizer.state_dict()}, **records}, buf)
    atomic_write_bytes(path, buf.getvalue())


def write_curve(path: Path, history: list[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(CURVE_COLUMNS), extrasaction="ignore")
    writer.writeheader()
    writer.writerows({**h, "step": i + 1} for i, h in enumerate(history))
    atomic_write_bytes(path, buf.getvalue().encode())


# --- the run ---------------------------------------------------------------------------------------------------


def train(cfg: Config, rewards: RewardSource | None = None, progress: bool = False) -> dict:
    """Run (or resume) the RL stage; -> the summary written to rl.out/metrics.json. `rewards` replaces the
    RewardPool of cfg.rl's Ray workers (tests, in-process scoring)."""
    import mlflow

    from pipeline.rl.rewards import RewardPool
    from pipeline.tracking import metric_names, start_run

    rl, out = cfg.rl, Path(cfg.rl.out)
    rollout_decode_config(cfg)  # the rollout policy's settings, checked before any work
    device = resolve_device(rl.device, "rl.device")
    resume = resume_path(cfg)
    if resume is None:
        start_fresh(out, [out / CHECKPOINT], "rl", rl.overwrite)
    state = read_checkpoint(resume, "cpu")[RL_STATE] if resume else {}
    if resume:
        check_resumable(state["settings"], cfg, resume)
    sft_path = state.get("reference", rl.checkpoint)
    policy, model_cfg = load_planner(resume or sft_path, map_location=device)
    reference = None
    if rl.lambda_kl > 0:
        reference = load_planner(sft_path, map_location=device)[0].requires_grad_(False)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=rl.lr, weight_decay=rl.weight_decay)
    if resume:
        optimizer.load_state_dict(state["optimizer"])
    start, history = int(state.get("step", 0)), list(state.get("history", []))
    if start > rl.steps:
        raise ValueError(f"rl.steps={rl.steps}: the checkpoint {resume} is already at step {start}")
    policy_cfg = dataclasses.replace(cfg, model=model_cfg.model, tokens=model_cfg.tokens)  # the run, its policy
    config = to_dict(policy_cfg)
    records = {RUN_INFO: run_info(sft_path),  # the SFT run's data, which the policy's weights started from
               RL_RUN_INFO: {"data": folder_record(cfg.data.out)}}

    with contextlib.ExitStack() as workers:
        pool = rewards if rewards is not None else workers.enter_context(RewardPool(cfg))
        sampler = workers.enter_context(rollout_source(policy_cfg))
        tags = {"checkpoint": str(sft_path), "data": cfg.data.out, **({"resumed_from": str(resume)} if resume else {})}
        with start_run(cfg, "rl", tags=tags), concurrent.futures.ThreadPoolExecutor(1, "rewards") as background:
            test_before = state.get("test_before") or test_split_pdms(policy, cfg)
            for decode, summary in test_before.items():
                mlflow.log_metrics(metric_names(summary, test_metric_prefix("before", decode)), step=0)

            def save(step: int) -> None:
                save_checkpoint(out / CHECKPOINT, policy, optimizer, config,
                                {"step": step, "history": history, "test_before": test_before,
                                 "reference": str(sft_path), "settings": resume_settings(cfg)}, records)

            scenes = train_scenes(cfg.data.out, rl.seed, rl.shuffle_buffer, start * rl.scenes_per_step)
            steps = range(start, rl.steps)
            bar = tqdm(steps, desc="rl", unit="step", file=sys.stderr, disable=not progress)
            for step in bar:
                samples = list(itertools.islice(scenes, rl.scenes_per_step))
                metrics = rl_step(policy, reference, optimizer, samples, step, cfg, sampler, pool, background)
                history.append(metrics)
                mlflow.log_metrics(metric_names(metrics, "rl"), step=step + 1)
                bar.set_postfix(reward=f"{metrics['reward_mean']:.3f}", kl=f"{metrics['kl']:.4f}")
                if (step + 1) % rl.checkpoint_every == 0 or step + 1 == rl.steps:
                    save(step + 1)
            if start == rl.steps:  # nothing left to run: the checkpoint stays what it was
                save(start)
            test_after = test_split_pdms(policy, cfg)
            for decode, summary in test_after.items():
                mlflow.log_metrics(metric_names(summary, test_metric_prefix("after", decode)), step=rl.steps)
            summary = run_summary(cfg, history, test_before, test_after)
            atomic_write_json(out / "metrics.json", summary)
            write_curve(out / "steps.csv", history)
            for name in ("metrics.json", "steps.csv"):
                mlflow.log_artifact(str(out / name))
    return summary


def test_name(when: str, decode: str) -> str:
    """before / after for greedy decoding (the names the greedy scores always had), before_sampled / ..."""
    return when if decode == TEST_DECODES[0] else f"{when}_{decode}"


def test_metric_prefix(when: str, decode: str) -> str:
    return f"rl/{test_name(when, decode)}"


def run_summary(cfg: Config, history: list[dict], before: dict, after: dict) -> dict:
    rl = cfg.rl
    group = rl.n_goals * rl.drafts_per_goal
    tail = history[-max(1, len(history) // 4):] if history else []
    mean = lambda key, rows: float(np.mean([h[key] for h in rows])) if rows else math.nan  # noqa: E731
    step_s = sum(h["time_step_s"] for h in history)
    return {
        "steps": len(history),
        "rollouts": len(history) * rl.scenes_per_step * group,
        "reward_mean_first_step": history[0]["reward_mean"] if history else math.nan,
        "reward_mean_last_quarter": mean("reward_mean", tail),
        "kl_last_quarter": mean("kl", tail),
        "clip_fraction_mean": mean("clip_fraction", history),
        "rollouts_per_s": len(history) * rl.scenes_per_step * group / step_s if step_s else math.nan,
        "reward_wait_share": sum(h["time_reward_wait_s"] for h in history) / step_s if step_s else math.nan,
        "test_samples": after[TEST_DECODES[0]]["samples"],
        **{f"test_{test_name(when, decode)}": {k: v for k, v in summary.items() if isinstance(v, dict)}
           for when, results in (("before", before), ("after", after)) for decode, summary in results.items()},
    }


def trainer_threads(cfg: Config) -> int:
    """rl.torch_threads, or the CPUs of this process that the local reward and rollout workers leave free (at
    least 1)."""
    if cfg.rl.torch_threads:
        return cfg.rl.torch_threads
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cpus - math.ceil(cfg.rl.worker_cpus))
