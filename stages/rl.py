"""Stage `rl`: composed-rollout RL of the SFT planner against PDMS rewards from Ray reward workers.

    python -m stages.rl [key=value ...]     e.g. rl.steps=100 data.out=data/ngsim \
                                            rl.checkpoint=outputs/sft_ngsim/last.ckpt rl.out=outputs/rl_ngsim

Reads rl.checkpoint (an SFT checkpoint) and the shards under data.out; writes rl.out/last.ckpt (a planner
checkpoint stages.evaluate reads: eval.checkpoint=outputs/rl/last.ckpt eval.label=RL), rl.out/metrics.json and
rl.out/steps.csv, and logs to MLflow. `rl.resume=last` continues a run. See pipeline.rl.train.
"""

from __future__ import annotations

import sys
import time

import torch

from pipeline.devices import resolve_device
from pipeline.model.checkpoint import trained_config
from pipeline.rl.rollout import rollout_decode_config
from pipeline.rl.train import TEST_DECODES, test_name, train, trainer_threads
from pipeline.tracking import open_store
from stages.common import exit_on, parse_args, refuse_settings_the_checkpoint_decides


def main(argv: list[str] | None = None) -> None:
    """`key=value` overrides as in every stage (stages.common.parse_args), then `train`."""
    cfg = parse_args(argv)
    start = time.perf_counter()
    with exit_on():
        open_store(cfg)  # the MLflow store answers, before any work
        resolve_device(cfg.rl.device, "rl.device")
        rollout_decode_config(cfg)
        if not cfg.rl.resume:
            refuse_settings_the_checkpoint_decides(cfg, trained_config(cfg.rl.checkpoint), cfg.rl.checkpoint, argv)
        torch.set_num_threads(trainer_threads(cfg))
        summary = train(cfg, progress=True)
    for decode in TEST_DECODES[:1 + cfg.rl.eval_sampled]:
        before, after = (summary[f"test_{test_name(when, decode)}"] for when in ("before", "after"))
        for method in ("draft", "autoedit"):
            print(f"test PDMS {method:>8} ({decode}): before {before[method]['pdms']:.1f}  "
                  f"after {after[method]['pdms']:.1f}")
    print(f"{summary['steps']} steps, reward {summary['reward_mean_first_step']:.3f} -> "
          f"{summary['reward_mean_last_quarter']:.3f} (last quarter) in {time.perf_counter() - start:.0f} s "
          f"-> {cfg.rl.out}", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1:])
