"""The RL loop on tiny shards: composed rollouts per scene, PDMS rewards of the final post-edit trajectories
(through the real RewardPool once), checkpoints that load as planners and resume to the same run, MLflow logs."""

import dataclasses
import itertools
import sys

import numpy as np
import pytest
import ray.cloudpickle
import torch

from data_prep.shards import DatasetWriter, encode_sample, read_manifest
from pipeline.config import to_dict
from pipeline.model.checkpoint import load_planner, read_checkpoint
from pipeline.pdms import Scorer
from pipeline.pdms.synthetic import busy_road
from pipeline.rl import train as rl_train
from pipeline.rl.rollout import sample_rollouts, transition_log_probs
from pipeline.tokens import GOAL_POSITIONS
from tests.factories import config_planner as tiny_planner
from tests.factories import rl_config as tiny_config

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # actors unpickle ToyRewards' scorer


def scene(seed: int, split: str):
    """A synthetic road scene with small random cameras (the tiny model's 16 x 32 images)."""
    s = busy_road(seed, n_objects=8, ego_speed=8.0)
    cams = np.random.default_rng(seed).integers(0, 256, (2, 3, 16, 32, 3), dtype=np.uint8)
    meta = {**s.meta, "log": f"busy_{seed}", "split": split, "source": "synthetic"}
    return dataclasses.replace(s, cameras=cams, meta=meta)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Tiny shards (6 train, 2 test scenes) and an SFT-layout checkpoint of a randomly initialised tiny planner."""
    root = tmp_path_factory.mktemp("rl")
    data = root / "data"
    with DatasetWriter(data, samples_per_shard=4) as writer:
        for i in range(8):
            writer.write(encode_sample(scene(i, "train" if i < 6 else "test")))
        writer.finish({}, {})
    cfg = tiny_config(f"data.out={data}")
    planner = tiny_planner(cfg, seed=1)
    sft = root / "sft.ckpt"
    torch.save({"hyper_parameters": {"config": to_dict(cfg)},
                "state_dict": {f"model.{k}": v for k, v in planner.state_dict().items()}}, sft)
    return root, data, sft


def run_cfg(world, out: str, *overrides: str):
    root, data, sft = world
    return tiny_config(f"data.out={data}", f"rl.checkpoint={sft}", f"rl.out={root / out}",
                       f"tracking.tracking_uri=sqlite:///{root / 'mlruns.db'}", "rl.scenes_per_step=2",
                       "rl.eval_samples=2", "eval.best_of=2", "eval.batch_size=2", "rl.lr=1e-3",
                       "rl.checkpoint_every=1", *overrides)


class ToyRewards:
    """In-process stand-in for the reward workers: closeness of the final waypoint to the expert's."""

    def score(self, batch):
        return [{"pdms": 1.0 / (1.0 + np.linalg.norm(c[:, -1, :2] - s.expert[-1, :2], axis=-1))} for s, c in batch]


def test_rollouts_are_groups_of_composed_draft_and_edit_transitions(world):
    cfg = run_cfg(world, "unused", "rl.temperature=0.7")
    planner, _ = load_planner(cfg.rl.checkpoint)
    samples = list(itertools.islice(rl_train.train_scenes(cfg.data.out, 0, 4), 3))
    rollouts = sample_rollouts(planner, samples, cfg, step=0)
    g, s = cfg.rl.n_goals * cfg.rl.drafts_per_goal, cfg.decode.s_draft + cfg.decode.k_edit
    record = rollouts.record
    assert (rollouts.n_scenes, rollouts.group_size) == (3, g)
    assert record.states.shape == (3 * g, s + 1, 16) and record.n_steps == s
    assert record.phases == ("draft",) * cfg.decode.s_draft + ("edit",) * cfg.decode.k_edit
    assert record.temperature == 0.7  # the rollout policy's, whatever decode.temperature says
    # rows b*G ... (b+1)*G - 1 are scene b's, each conditioned on one of that scene's goals
    goals = rollouts.plans.goals.tokens  # (B, N_g, 2)
    for row in range(3 * g):
        b = row // g
        assert (record.states[row, 0, list(GOAL_POSITIONS)] == goals[b]).all(-1).any()
    poses = rollouts.final_poses(planner)
    assert poses.shape == (3, g, 8, 3)
    np.testing.assert_allclose(poses[1, 2], planner.tokenizer.to_poses(record.final[g + 2]).double().numpy())
    assert all(entry[0] is sample for entry, sample in zip(rollouts.reward_batch(planner), samples))
    assert rollouts.edit_tokens().sum() > 0  # the sampled editor rewrote tokens
    with torch.no_grad():
        assert torch.allclose(transition_log_probs(planner, rollouts), record.log_probs, atol=1e-5)


def test_edit_credit_on_decisions_credits_kept_tokens_of_the_edit_rounds_too(world):
    cfg = run_cfg(world, "unused", "rl.temperature=0.7")
    planner, _ = load_planner(cfg.rl.checkpoint)
    samples = list(itertools.islice(rl_train.train_scenes(cfg.data.out, 0, 4), 2))
    rollouts = sample_rollouts(planner, samples, cfg, step=0)
    record = rollouts.record
    changed, phases = rollouts.transitions(credit_goal=True, edit_credit="changed")
    decided, same_phases = rollouts.transitions(credit_goal=True, edit_credit="decisions")
    assert phases == same_phases and phases[0] == "goal"
    edit = torch.tensor([p == "edit" for p in phases])
    assert torch.equal(changed[:, ~edit], decided[:, ~edit])  # the goal and drafting steps alike
    assert torch.equal(changed[:, edit], record.changed[:, record.in_phase("edit")])
    kept = decided[:, edit] & ~changed[:, edit]
    assert kept.any() and not (decided[:, edit] < changed[:, edit]).any()  # a superset: rewrites and keeps
    # a kept decision's recorded log-probability is the policy's for the token it kept, and replays to it
    with torch.no_grad():
        replayed = transition_log_probs(planner, rollouts)
    assert torch.allclose(replayed, record.log_probs, atol=1e-5)
    assert (record.log_probs[:, record.in_phase("edit")][kept] < 0).all()


def test_credit_shares_weigh_each_phase_by_its_credited_tokens_and_advantages():
    credit = torch.zeros(2, 3, 16, dtype=torch.bool)
    credit[:, 0, 14:] = True  # goal: 2 tokens per row
    credit[0, 1, :4] = True  # draft: 4 tokens in row 0
    credit[1, 2, :2] = True  # edit: 2 tokens in row 1
    advantages = torch.tensor([[1.0, 0.5, 9.0], [-1.0, 3.0, -2.0]])
    shares = rl_train.credit_shares(advantages, credit, ("goal", "draft", "edit"))
    total = 2 * 1 + 2 * 1 + 4 * 0.5 + 2 * 2  # sum of |A| over credited tokens
    assert shares == pytest.approx({"goal": 4 / total, "draft": 2 / total, "edit": 4 / total})
    per_rollout = rl_train.credit_shares(torch.tensor([2.0, -2.0]), credit, ("goal", "draft", "edit"))
    assert per_rollout == pytest.approx({"goal": 0.4, "draft": 0.4, "edit": 0.2})  # |A| alike: token counts
    assert rl_train.credit_shares(torch.zeros(2, 3), credit, ("goal", "draft", "edit"))["edit"] == 0.0


def test_goal_baseline_scores_the_goal_against_the_scene_and_later_steps_against_their_goal(world):
    cfg = run_cfg(world, "unused")
    planner, _ = load_planner(cfg.rl.checkpoint)
    samples = list(itertools.islice(rl_train.train_scenes(cfg.data.out, 0, 4), 2))
    rollouts = sample_rollouts(planner, samples, cfg, step=0)
    reward = torch.tensor([[0.0, 1.0, 2.0, 3.0], [1.0, 1.0, 1.0, 1.0]])  # 2 goals x 2 drafts per scene
    _, phases = rollouts.transitions(credit_goal=True)
    adv = rl_train.transition_advantages(reward, rollouts, phases, "goal")
    assert adv.shape == (8, len(phases))
    # scene 0: goal means 0.5 and 2.5 against the scene's 1.5; each draft against its goal's mean
    assert adv[:4, 0].tolist() == [-1.0, -1.0, 1.0, 1.0]
    assert (adv[:4, 1:] == torch.tensor([-0.5, 0.5, -0.5, 0.5])[:, None]).all()
    assert (adv[4:] == 0).all()
    assert torch.equal(rl_train.transition_advantages(reward, rollouts, phases, "group"),
                       (reward - reward.mean(1, keepdim=True)).flatten())


def test_short_run_resumes_to_the_uninterrupted_run_and_loads_as_a_planner(world):
    whole = rl_train.train(run_cfg(world, "whole", "rl.steps=3"), rewards=ToyRewards())
    rl_train.train(run_cfg(world, "parts", "rl.steps=2"), rewards=ToyRewards())
    parts = rl_train.train(run_cfg(world, "parts", "rl.steps=3", "rl.resume=last"), rewards=ToyRewards())
    root = world[0]
    a, b = (read_checkpoint(root / name / "last.ckpt") for name in ("whole", "parts"))
    assert a["rl_state"]["step"] == b["rl_state"]["step"] == 3
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert [h["reward_mean"] for h in a["rl_state"]["history"]] == [h["reward_mean"] for h in b["rl_state"]["history"]]
    assert whole["test_before"] == parts["test_before"] and whole["test_after"] == parts["test_after"]
    # the weights moved, and the RL checkpoint is a planner checkpoint the evaluation stage can load
    sft, _ = load_planner(world[2])
    rl, cfg = load_planner(root / "whole" / "last.ckpt")
    assert cfg.model == sft_cfg_model(world) and not all(
        torch.equal(p, q) for p, q in zip(sft.state_dict().values(), rl.state_dict().values()))
    assert whole["steps"] == 3 and whole["rollouts"] == 3 * 2 * 4
    assert set(whole["test_after"]) >= {"draft", "autoedit", "best_of_2", "pdm_closed"}
    assert set(whole["test_after_sampled"]) >= {"draft", "autoedit"}  # rl.eval_sampled: also at rl.temperature
    assert whole["test_after_sampled"] != whole["test_after"]
    lines = (root / "whole" / "steps.csv").read_text().splitlines()
    assert lines[0].startswith("step,reward_mean") and len(lines) == 4


def test_the_rl_checkpoint_records_what_its_sft_run_and_its_rollouts_trained_on(world):
    from pipeline.training.checkpoint import RUN_INFO
    from pipeline.training.transfer import trained_on

    root, data, sft = world
    recorded = root / "sft_recorded.ckpt"  # the SFT checkpoint with the run record an SFT run writes
    torch.save({**torch.load(sft, weights_only=True),
                RUN_INFO: {"data": {"location": "data/elsewhere", "content_hash": "abc123"}, "mlflow_run_id": None}},
               recorded)
    rl_train.train(run_cfg(world, "recorded", "rl.steps=1", f"rl.checkpoint={recorded}"), rewards=ToyRewards())
    content_hash = read_manifest(data)["content_hash"]
    assert trained_on(str(root / "recorded" / "last.ckpt")) == [
        {"location": "data/elsewhere", "content_hash": "abc123", "share": 1.0, "stage": "sft", "sources": None},
        {"location": str(data), "content_hash": content_hash, "share": None, "stage": "rl", "sources": ["synthetic"]},
    ]


def sft_cfg_model(world):
    return load_planner(world[2])[1].model


def test_first_step_matches_a_manual_reconstruction_and_logs_to_mlflow(world):
    """Step 1 from scratch: the same scenes, rollouts and rewards rebuilt by hand; KL is 0 before any update."""
    import mlflow

    cfg = run_cfg(world, "manual", "rl.steps=1", "rl.inner_steps=1")
    summary = rl_train.train(cfg, rewards=ToyRewards())
    history = read_checkpoint(world[0] / "manual" / "last.ckpt")["rl_state"]["history"]
    planner, _ = load_planner(cfg.rl.checkpoint)
    samples = list(itertools.islice(rl_train.train_scenes(cfg.data.out, cfg.rl.seed, cfg.rl.shuffle_buffer), 2))
    rollouts = sample_rollouts(planner, samples, cfg, step=0)
    expected = np.concatenate([r["pdms"] for r in ToyRewards().score(rollouts.reward_batch(planner))])
    assert history[0]["reward_mean"] == pytest.approx(expected.mean(), rel=1e-12)
    assert history[0]["kl"] == 0.0 and history[0]["ratio_max"] == 1.0 and history[0]["clip_fraction"] == 0.0
    assert sum(history[0][f"credit_share_{p}"] for p in ("goal", "draft", "edit")) == pytest.approx(1.0)
    assert history[0]["edit_decisions"] >= history[0]["edit_tokens"]
    assert summary["steps"] == 1

    mlflow.set_tracking_uri(cfg.tracking.tracking_uri)
    run = mlflow.search_runs(experiment_names=[cfg.tracking.experiment], output_format="list",
                             order_by=["start_time DESC"])[0]
    assert run.data.tags["stage"] == "rl"
    for key in ("rl/reward_mean", "rl/reward_std", "rl/kl", "rl/clip_fraction", "rl/reward_wait_share",
                "rl/before/draft/pdms", "rl/after/autoedit/pdms", "rl/after_sampled/autoedit/pdms",
                "rl/credit_share_edit", "rl/edit_decisions", "rl/after/copy_rate_visible"):
        assert key in run.data.metrics, key
    assert run.data.params["rl.credit_edit"] == "True"


def test_resume_refuses_other_settings(world):
    rl_train.train(run_cfg(world, "strict", "rl.steps=1"), rewards=ToyRewards())
    with pytest.raises(ValueError, match="rl.credit_edit"):
        rl_train.train(run_cfg(world, "strict", "rl.steps=2", "rl.resume=last", "rl.credit_edit=false"),
                       rewards=ToyRewards())
    with pytest.raises(FileNotFoundError, match="rl.resume"):
        rl_train.train(run_cfg(world, "nothing_here", "rl.resume=last"), rewards=ToyRewards())


def test_a_step_with_the_ray_reward_workers_rewards_the_pdms_of_the_final_trajectories(world, local_ray):
    cfg = run_cfg(world, "ray", "rl.steps=1", "rl.reward_workers=2", "rl.eval_samples=1", "rl.credit_edit=false",
                  "rl.lambda_kl=0")
    rl_train.train(cfg)  # rewards from RewardPool(cfg): two Ray actors holding pipeline.pdms.Scorer
    history = read_checkpoint(world[0] / "ray" / "last.ckpt")["rl_state"]["history"]
    planner, _ = load_planner(cfg.rl.checkpoint)
    samples = list(itertools.islice(rl_train.train_scenes(cfg.data.out, cfg.rl.seed, cfg.rl.shuffle_buffer), 2))
    rollouts = sample_rollouts(planner, samples, cfg, step=0)
    scorer = Scorer(cfg.pdms)
    pdms = np.stack([scorer.score(s, c)["pdms"] for s, c in rollouts.reward_batch(planner)])
    assert history[0]["reward_mean"] == pytest.approx(pdms.mean(), abs=1e-12)
    assert history[0]["reward_group_std"] == pytest.approx(pdms.std(axis=1).mean(), abs=1e-12)
    assert {"reward_nc", "reward_dac", "reward_ep"} <= set(history[0])
