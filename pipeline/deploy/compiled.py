"""The torch planner's cached path through torch.compile, for the decode loop on a GPU: the merged prefill + goal
pass (full frames), the prompt pass alone (ASD lite frames) and the action pass, each captured whole and, by
default, replayed as CUDA graphs (the `cudagraphs` backend: torch's own kernels, no code generation, so compiling
takes seconds rather than minutes). A batch-1 frame on a GPU is launch-bound (thousands of small kernels,
pipeline.deploy.cost): graph replay cuts the launch cost, not the FLOPs; `compile_options` can ask for inductor's
fusion instead (mode="reduce-overhead"). Behind the deployed planner's interface (pipeline.deploy.protocol), so
plan() and the decode schedules run through it unchanged.

Outputs are cloned: a CUDA graph writes each replay's results into the same memory, and the prompt's K/V must
outlive the action passes of its frame.
"""

from __future__ import annotations

import torch

from pipeline.model.inputs import PlannerInputs
from pipeline.model.kv import PromptCache
from pipeline.model.planner import Planner
from pipeline.tokens import TrajectoryTokenizer

CUDA_GRAPHS = {"backend": "cudagraphs"}


class CompiledPlanner:
    def __init__(self, planner: Planner, **compile_options):
        """`compile_options`: torch.compile's (CUDA_GRAPHS by default)."""
        self.tokenizer: TrajectoryTokenizer = planner.tokenizer
        options = compile_options or CUDA_GRAPHS

        def prompt(inputs: PlannerInputs):
            cache = planner.encode_prompt(inputs)
            return cache.keys, cache.values, cache.prompt_valid

        def prompt_with_goal(inputs: PlannerInputs):
            cache = planner.encode_prompt_with_goal(inputs)
            return cache.keys, cache.values, cache.prompt_valid, cache.goal_logits

        def actions(keys, values, valid, action_tokens, rows):
            return planner.action_logits(PromptCache(keys, values, valid), action_tokens, rows)

        self._prompt = torch.compile(prompt, **options)
        self._prompt_with_goal = torch.compile(prompt_with_goal, **options)
        self._actions = torch.compile(actions, **options)

    def encode_prompt(self, inputs: PlannerInputs) -> PromptCache:
        return _cloned(*self._prompt(inputs))

    def encode_prompt_with_goal(self, inputs: PlannerInputs) -> PromptCache:
        return _cloned(*self._prompt_with_goal(inputs))

    def action_logits(self, cache: PromptCache, action_tokens: torch.Tensor,
                      rows: torch.Tensor | None = None) -> torch.Tensor:
        if rows is None:
            rows = torch.arange(cache.batch_size, device=action_tokens.device)
        return self._actions(cache.keys, cache.values, cache.prompt_valid, action_tokens, rows).clone()


def _cloned(keys, values, valid, goal=None) -> PromptCache:
    return PromptCache(tuple(k.clone() for k in keys), tuple(v.clone() for v in values), valid.clone(),
                       None if goal is None else goal.clone())
