"""The planner: camera encoder, prompt-causal / action-bidirectional backbone, action head, prompt KV cache."""

from pipeline.model.inputs import PlannerInputs, inputs_from_samples
from pipeline.model.kv import PromptCache
from pipeline.model.planner import Planner, build_planner, parameter_counts
from pipeline.model.spec import ModelSpec, resolve_spec

__all__ = ["ModelSpec", "Planner", "PlannerInputs", "PromptCache", "build_planner", "inputs_from_samples",
           "parameter_counts", "resolve_spec"]
