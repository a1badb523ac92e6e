"""The exported graphs under onnxruntime, behind the cached-path interface decoding needs
(pipeline.decode.protocol), so plan(), the decode schedules and the benchmarks decode through them unchanged.
Tensors cross as numpy arrays on the CPU."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from pipeline.deploy.graphs import ACTION_INPUTS, ACTIONS_FILE, PROMPT_FILE, prompt_input_names
from pipeline.model.inputs import PlannerInputs
from pipeline.model.kv import PromptCache
from pipeline.model.spec import ModelSpec
from pipeline.tokens import TrajectoryTokenizer


def _session(path: Path, threads: int):
    import onnxruntime as ort

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no exported graph (run stages.export first)")
    options = ort.SessionOptions()
    # Decoding alternates graph runs with torch work (goal NMS, token updates): idle onnxruntime threads that spin
    # waiting for the next run take the cores that work needs (several times slower per frame: docs/deploy.md).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


class OnnxPlanner:
    """The cached path of an exported planner (pipeline.decode.protocol.CachedPlanner), run by onnxruntime."""

    def __init__(self, prompt_session, action_session, spec: ModelSpec, tokenizer: TrajectoryTokenizer):
        self.prompt_session, self.action_session = prompt_session, action_session
        self.spec, self.tokenizer = spec, tokenizer
        self.prompt_inputs = prompt_input_names(spec.route_points)
        got = tuple(i.name for i in prompt_session.get_inputs())
        if got != self.prompt_inputs:
            raise ValueError(f"{PROMPT_FILE}: expected inputs {self.prompt_inputs} for model.route_points="
                             f"{spec.route_points}, the graph has {got} (exported from another model?)")

    @classmethod
    def load(cls, folder: str | Path, spec: ModelSpec, tokenizer: TrajectoryTokenizer,
             threads: int = 0) -> OnnxPlanner:
        """The graphs in `folder` (export_onnx's files); `threads` onnxruntime intra-op threads, 0 = its default."""
        folder = Path(folder)
        return cls(_session(folder / PROMPT_FILE, threads), _session(folder / ACTIONS_FILE, threads), spec,
                   tokenizer)

    def encode_prompt(self, inputs: PlannerInputs) -> PromptCache:
        feed = {name: getattr(inputs, name) for name in self.prompt_inputs}
        missing = [n for n, v in feed.items() if v is None]
        if missing:
            raise ValueError(f"encode_prompt: the exported prompt graph needs {missing} (model.route_points="
                             f"{self.spec.route_points})")
        keys, values, valid = self.prompt_session.run(None, {n: v.cpu().numpy() for n, v in feed.items()})
        return PromptCache(tuple(torch.from_numpy(keys)), tuple(torch.from_numpy(values)), torch.from_numpy(valid))

    def action_logits(self, cache: PromptCache, action_tokens: torch.Tensor,
                      rows: torch.Tensor | None = None) -> torch.Tensor:
        if rows is None:
            if action_tokens.shape[0] != cache.batch_size:
                raise ValueError(f"action_tokens: {action_tokens.shape[0]} rows for a cache of {cache.batch_size}; "
                                 "pass rows= to map each action row to its prompt row")
            rows = torch.arange(cache.batch_size)
        arrays = (torch.stack(cache.keys), torch.stack(cache.values), cache.prompt_valid, action_tokens, rows)
        feed = dict(zip(ACTION_INPUTS, (np.ascontiguousarray(a.cpu().numpy()) for a in arrays)))
        return torch.from_numpy(self.action_session.run(None, feed)[0])
