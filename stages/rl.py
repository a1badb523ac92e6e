"""Stage `rl`: composed-rollout RL of the SFT planner against PDMS rewards from Ray reward workers.

    python -m stages.rl [key=value ...]     e.g. rl.steps=100 data.out=data/ngsim \
                                            rl.checkpoint=outputs/sft_ngsim/last.ckpt rl.out=outputs/rl_ngsim

Reads rl.checkpoint (an SFT checkpoint) and the shards under data.out; writes rl.out/last.ckpt (a planner
checkpoint stages.evaluate reads: eval.checkpoint=outputs/rl/last.ckpt eval.label=RL), rl.out/metrics.json and
rl.out/steps.csv, and logs to MLflow. `rl.resume=last` continues a run. See pipeline.rl.train.
"""

from __future__ import annotations

import sys

from pipeline.rl.train import main

if __name__ == "__main__":
    main(sys.argv[1:])
