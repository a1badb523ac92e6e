"""Decision - draft - reflect decoding (paper §4): goal proposal by top-k + NMS, masked drafting, AutoEdit,
and the batched loop with its recorded rollout. The algorithm only: evaluating plans is pipeline.evaluation's job."""

from pipeline.decode.goals import Goals, nms, propose_goals
from pipeline.decode.plan import Plans, plan, plan_cached
from pipeline.decode.policy import Sampling
from pipeline.decode.protocol import CachedPlanner, goal_log_posterior
from pipeline.decode.schedules import FramePlans, StreamPlanner
from pipeline.decode.steps import PHASES, Rollout, replay_log_probs, run_steps

__all__ = ["CachedPlanner", "FramePlans", "Goals", "PHASES", "Plans", "Rollout", "Sampling", "StreamPlanner",
           "goal_log_posterior", "nms", "plan", "plan_cached", "propose_goals", "replay_log_probs", "run_steps"]
