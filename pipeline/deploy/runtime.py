"""The exported graphs under onnxruntime, behind the cached-path interface decoding needs
(pipeline.decode.protocol), so plan(), the decode schedules and the benchmarks decode through them unchanged.
Tensors cross as numpy arrays on the CPU.

Three runtimes, each an onnxruntime execution provider: the CPU's, CUDA's, and TensorRT's with FP16 engines built
from the graphs. `runtimes()` says which this machine has, and why not the others.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.config import ExportConfig
from pipeline.deploy.graphs import (
    ACTION_INPUTS,
    ACTIONS_FILE,
    PREFILL_FILE,
    PREFILL_OUTPUTS,
    PROMPT_FILE,
    PROMPT_OUTPUTS,
    prompt_input_names,
)
from pipeline.errors import ConfigError
from pipeline.model.inputs import PlannerInputs
from pipeline.model.kv import PromptCache
from pipeline.model.spec import ModelSpec
from pipeline.tokens import TrajectoryTokenizer

AUTO, CPU, CUDA, TENSORRT = ExportConfig.RUNTIMES
CPU_PROVIDER = "CPUExecutionProvider"


@dataclass(frozen=True)
class Runtime:
    name: str  # CPU, CUDA or TENSORRT
    providers: tuple = ()  # onnxruntime's providers, with their options, first choice first; () where unavailable
    unavailable: str = ""  # why this machine cannot run it ("" where it can)


def _missing(provider: str, available: list[str]) -> str:
    """Why onnxruntime cannot run `provider` here, or "" where it can."""
    if provider not in available:
        return f"onnxruntime has no {provider} (its providers: {', '.join(available)})"
    return "" if torch.cuda.is_available() else "no CUDA device"


def runtimes(engine_cache: str | Path) -> dict[str, Runtime]:
    """Every runtime by name, as this machine has it. TensorRT builds FP16 engines from the graphs on the first
    run of each input shape and keeps them under `engine_cache` (made where TensorRT is available)."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    out = {CPU: Runtime(CPU, (CPU_PROVIDER,))}
    why = _missing("CUDAExecutionProvider", available)
    out[CUDA] = Runtime(CUDA, () if why else ("CUDAExecutionProvider",),
                        why and f"CUDAExecutionProvider not available: {why}")
    try:
        import tensorrt  # noqa: F401  (the engines need its libraries; onnxruntime's provider loads them)
        why = "no CUDA device" if not torch.cuda.is_available() else _missing("TensorrtExecutionProvider", available)
    except ImportError as e:
        why = str(e)
    if not why:
        Path(engine_cache).mkdir(parents=True, exist_ok=True)
    options = {"trt_fp16_enable": True, "trt_engine_cache_enable": True, "trt_engine_cache_path": str(engine_cache)}
    # CUDA's provider second: it runs the nodes TensorRT does not take (session.get_providers() lists both)
    out[TENSORRT] = Runtime(TENSORRT, () if why else (("TensorrtExecutionProvider", options), "CUDAExecutionProvider"),
                            why and f"TensorRT not available: {why}")
    return out


def pick_runtime(name: str, available: dict[str, Runtime]) -> Runtime:
    """The runtime export.runtime names (auto: the first of TensorRT, CUDA, CPU this machine has); one named that
    this machine lacks is refused with the reason."""
    if name == AUTO:
        return next(available[n] for n in (TENSORRT, CUDA, CPU) if not available[n].unavailable)
    if available[name].unavailable:
        raise ConfigError(f"export.runtime={name}: {available[name].unavailable}")
    return available[name]


def _session(path: Path, threads: int, providers: tuple = (CPU_PROVIDER,)):
    import onnxruntime as ort

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no exported graph (run stages.export first)")
    options = ort.SessionOptions()
    # Decoding alternates graph runs with torch work (goal NMS, token updates): idle onnxruntime threads that spin
    # waiting for the next run take the cores that work needs (several times slower per frame: docs/deploy.md).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads:
        options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(path), sess_options=options, providers=list(providers))
    # onnxruntime falls back to the CPU, with a warning only, when a provider fails to load (missing CUDA or
    # TensorRT libraries) or fails a run: refuse the first and turn the second into an error, or a CPU run would be
    # measured as the GPU's.
    wanted = providers[0] if isinstance(providers[0], str) else providers[0][0]
    if wanted not in session.get_providers():
        raise RuntimeError(f"{path}: onnxruntime did not take {wanted} (it runs {session.get_providers()}); see its "
                           "log for why")
    session.disable_fallback()
    return session


class OnnxPlanner:
    """The cached path of an exported planner (pipeline.deploy.protocol.DeployedPlanner), run by onnxruntime: the
    prompt graph for full frames (encode_prompt_with_goal), the prefill graph for frames that need no goal
    (encode_prompt), the action graph for every action pass."""

    def __init__(self, prompt_session, prefill_session, action_session, spec: ModelSpec,
                 tokenizer: TrajectoryTokenizer):
        self.prompt_session, self.prefill_session, self.action_session = prompt_session, prefill_session, action_session
        self.spec, self.tokenizer = spec, tokenizer
        self.prompt_inputs = prompt_input_names(spec.route_points)
        for file, session, outputs in ((PROMPT_FILE, prompt_session, PROMPT_OUTPUTS),
                                       (PREFILL_FILE, prefill_session, PREFILL_OUTPUTS)):
            got = tuple(i.name for i in session.get_inputs())
            if got != self.prompt_inputs:
                raise ValueError(f"{file}: expected inputs {self.prompt_inputs} for model.route_points="
                                 f"{spec.route_points}, the graph has {got} (exported from another model?)")
            got = tuple(o.name for o in session.get_outputs())
            if got != outputs:
                raise ValueError(f"{file}: expected outputs {outputs}, the graph has {got} (exported by an earlier "
                                 "version? export again)")

    @classmethod
    def load(cls, folder: str | Path, spec: ModelSpec, tokenizer: TrajectoryTokenizer,
             threads: int = 0, providers: tuple = (CPU_PROVIDER,)) -> OnnxPlanner:
        """The graphs in `folder` (export_onnx's files); `threads` onnxruntime intra-op threads, 0 = its default;
        `providers` a Runtime's (the CPU's by default)."""
        folder = Path(folder)
        return cls(*(_session(folder / name, threads, providers) for name in (PROMPT_FILE, PREFILL_FILE, ACTIONS_FILE)),
                   spec, tokenizer)

    @property
    def providers(self) -> list[str]:
        """The execution providers onnxruntime runs the action graph with, first choice first."""
        return self.action_session.get_providers()

    def encode_prompt(self, inputs: PlannerInputs) -> PromptCache:
        """The prompt alone (the prefill graph): a cache without goal logits."""
        return PromptCache(*self._run(self.prefill_session, PREFILL_FILE, inputs))

    def encode_prompt_with_goal(self, inputs: PlannerInputs) -> PromptCache:
        """The merged prefill + goal (the prompt graph): the cache carries the goal logits, which the goal posterior
        reads (pipeline.decode.protocol.goal_log_posterior) instead of an action pass."""
        return PromptCache(*self._run(self.prompt_session, PROMPT_FILE, inputs))

    def _run(self, session, file: str, inputs: PlannerInputs) -> tuple:
        """`file`'s graph on `inputs`: (stacked keys, stacked values, validity[, goal logits]) -> (keys per layer,
        values per layer, ...)."""
        feed = {name: getattr(inputs, name) for name in self.prompt_inputs}
        missing = [n for n, v in feed.items() if v is None]
        if missing:
            raise ValueError(f"{file}: the exported graph needs inputs {missing} (model.route_points="
                             f"{self.spec.route_points}), the planner inputs have none")
        keys, values, *rest = (torch.from_numpy(a) for a in
                               session.run(None, {n: v.cpu().numpy() for n, v in feed.items()}))
        return tuple(keys), tuple(values), *rest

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
