"""What a deployed planner has beyond decoding's cached path (pipeline.decode.protocol): the merged prefill +
goal of a full frame. `encode_prompt` stays the prompt alone, what an ASD lite frame runs. The torch Planner, the
onnxruntime planner and the compiled planner have both."""

from __future__ import annotations

from typing import Protocol

from pipeline.decode.protocol import CachedPlanner
from pipeline.model.inputs import PlannerInputs
from pipeline.model.kv import PromptCache


class DeployedPlanner(CachedPlanner, Protocol):
    def encode_prompt_with_goal(self, inputs: PlannerInputs) -> PromptCache:
        """The prompt's K/V and the goal logits of a fully masked action block, from one pass."""
        ...
