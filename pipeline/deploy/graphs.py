"""The planner's cached path as three exportable modules, and their export to ONNX (torch.onnx, dynamo exporter).

`prompt` is the merged prefill + goal pass of a full frame (Planner.encode_prompt_with_goal): the fully masked
action block rides along with the prompt, so the graph also returns the goal pass's logits and the goal posterior
costs no `actions` run. `prefill` is the prompt alone (Planner.encode_prompt), for an ASD lite frame, which skips
the decision (paper Table 4: its prefill drops the goal). The graphs take a dynamic batch: scenes for `prompt` and
`prefill`, action rows for `actions` (rows may repeat a scene, as plan() fans each scene out to N_g goals x I
drafts). Each layer's K/V travel stacked, (layers, B, heads, P, d_head), so the graph signature does not depend on
the depth.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from pipeline.model.inputs import EGO_FEATURES, ROUTE_FEATURES, PlannerInputs
from pipeline.model.kv import PromptCache
from pipeline.model.planner import Planner
from pipeline.model.spec import N_CAMERAS, N_FRAMES
from pipeline.scene import HISTORY_STEPS
from pipeline.tokens import ACTION_TOKENS

PROMPT_FILE, PREFILL_FILE, ACTIONS_FILE = "prompt.onnx", "prefill.onnx", "actions.onnx"
PROMPT_OUTPUTS = ("keys", "values", "prompt_valid", "goal_logits")
PREFILL_OUTPUTS = PROMPT_OUTPUTS[:3]
# Weights past this many bytes are kept beside the graph (weights_file), under onnx's 2 GB limit on one file and
# under torch.onnx's own switch to external data (1.5 GB), so this rule alone decides.
WEIGHTS_INLINE_MAX_BYTES = 1 << 30
ACTION_INPUTS = ("keys", "values", "prompt_valid", "action_tokens", "rows")


def prompt_input_names(route_points: int) -> tuple[str, ...]:
    return ("cameras", "instruction", "ego") + (("route", "route_valid") if route_points else ())


class PromptGraph(nn.Module):
    """(cameras, instruction, ego[, route, route_valid]) -> stacked prompt keys, values, prompt validity and, with
    `goal`, the goal logits (B, 16, V) of a fully masked action block."""

    def __init__(self, planner: Planner, goal: bool):
        super().__init__()
        self.planner, self.goal = planner, goal

    def forward(self, cameras: torch.Tensor, instruction: torch.Tensor, ego: torch.Tensor,
                route: torch.Tensor | None = None, route_valid: torch.Tensor | None = None):
        inputs = PlannerInputs(cameras, instruction, ego, route, route_valid)
        cache = self.planner.encode_prompt_with_goal(inputs) if self.goal else self.planner.encode_prompt(inputs)
        kv = torch.stack(cache.keys), torch.stack(cache.values), cache.prompt_valid
        return (*kv, cache.goal_logits) if self.goal else kv


class ActionGraph(nn.Module):
    """(stacked prompt K/V, prompt validity, action tokens (R, 16), rows (R,)) -> logits (R, 16, V)."""

    def __init__(self, planner: Planner):
        super().__init__()
        self.planner = planner

    def forward(self, keys: torch.Tensor, values: torch.Tensor, prompt_valid: torch.Tensor,
                action_tokens: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        cache = PromptCache(tuple(keys.unbind(0)), tuple(values.unbind(0)), prompt_valid)
        return self.planner.action_logits(cache, action_tokens, rows)


@dataclass(frozen=True)
class ExportedGraphs:
    prompt: Path
    prefill: Path
    actions: Path

    @property
    def files(self) -> tuple[Path, ...]:
        """The graphs and, for a graph whose weights are kept beside it, its weights file."""
        return tuple(p for graph in (self.prompt, self.prefill, self.actions)
                     for p in (graph, weights_file(graph)) if p.exists())


def weights_file(graph: Path) -> Path:
    """Where a graph too large for one ONNX file keeps its weights (ONNX external data: onnx's protobuf files stop
    at 2 GB, and the paper-size planner's fp32 weights pass that)."""
    return graph.with_name(graph.name + ".data")


def example_inputs(planner: Planner, scenes: int = 2) -> PlannerInputs:
    """Inputs of the right shapes and dtypes to trace with (the graphs do not depend on their values)."""
    spec, g = planner.spec, torch.Generator().manual_seed(0)
    route = route_valid = None
    if spec.route_points:
        route = torch.randn(scenes, spec.route_points, ROUTE_FEATURES, generator=g)
        route_valid = torch.ones(scenes, spec.route_points, dtype=torch.bool)
    return PlannerInputs(
        cameras=torch.randint(0, 256, (scenes, N_FRAMES, N_CAMERAS, spec.image_height, spec.image_width, 3),
                              generator=g, dtype=torch.uint8),
        instruction=torch.randint(2, 20, (scenes, spec.instruction_tokens), generator=g),
        ego=torch.randn(scenes, HISTORY_STEPS, EGO_FEATURES, generator=g), route=route, route_valid=route_valid)


def _export(module: nn.Module, args: tuple, names: tuple[str, ...], outputs: tuple[str, ...], dynamic: tuple,
            path: Path) -> None:
    """Export into a fresh folder beside `path`, then move the files in: an interrupted export leaves no
    half-written graph. A planner whose weights pass WEIGHTS_INLINE_MAX_BYTES has them in weights_file(path),
    which the graph names relative to itself; it moves in before the graph, and a weights file left by an earlier,
    larger export is removed."""
    external = sum(p.numel() * p.element_size() for p in module.parameters()) > WEIGHTS_INLINE_MAX_BYTES
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.name}.") as tmp:
        staged = Path(tmp) / path.name
        torch.onnx.export(module, args, str(staged), input_names=list(names), output_names=list(outputs),
                          dynamo=True, dynamic_shapes=dynamic, external_data=external, verbose=False)
        if weights_file(staged).exists():
            os.replace(weights_file(staged), weights_file(path))
        else:
            weights_file(path).unlink(missing_ok=True)
        os.replace(staged, path)


@torch.no_grad()
def export_onnx(planner: Planner, out: str | Path) -> ExportedGraphs:
    """Write out/prompt.onnx, out/prefill.onnx and out/actions.onnx for this planner (moved to the CPU in eval mode
    for tracing)."""
    if planner.training:
        raise ValueError("export_onnx: expected planner.eval() (dropout would be traced into the graphs)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    planner = planner.cpu()
    inputs = example_inputs(planner)
    names = prompt_input_names(planner.spec.route_points)
    prompt_args = tuple(getattr(inputs, n) for n in names)
    scenes, rows_dim = torch.export.Dim("scenes", min=1), torch.export.Dim("action_rows", min=1)
    files = ExportedGraphs(out / PROMPT_FILE, out / PREFILL_FILE, out / ACTIONS_FILE)
    for goal, outputs, path in ((True, PROMPT_OUTPUTS, files.prompt), (False, PREFILL_OUTPUTS, files.prefill)):
        _export(PromptGraph(planner, goal), prompt_args, names, outputs, tuple({0: scenes} for _ in names), path)
    keys, values, valid = PromptGraph(planner, goal=False)(*prompt_args)
    rows = torch.arange(inputs.batch_size).repeat_interleave(3)
    tokens = torch.full((len(rows), ACTION_TOKENS), planner.tokenizer.mask_id)
    _export(ActionGraph(planner), (keys, values, valid, tokens, rows), ACTION_INPUTS, ("logits",),
            ({1: scenes}, {1: scenes}, {0: scenes}, {0: rows_dim}, {0: rows_dim}), files.actions)
    return files
