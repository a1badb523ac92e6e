"""Deployment: the planner as three ONNX graphs and an onnxruntime planner that decodes through them.

    files = export_onnx(planner, "outputs/export")          # prompt.onnx, prefill.onnx, actions.onnx
    runtime = OnnxPlanner.load("outputs/export", planner.spec, planner.tokenizer)
    plans = plan(runtime, inputs, cfg.decode)                # the same decode loop as the torch planner

The graphs split where the planner's cached path splits (pipeline.model.kv): `prompt` runs once per full frame
and returns every layer's prompt K/V and the goal logits (the merged prefill + goal); `prefill` returns the K/V
alone, for an ASD lite frame, which needs no goal; `actions` runs once per drafting step and AutoEdit round over
any number of action rows, each mapped to its scene's prompt row.
"""

from pipeline.deploy.graphs import ExportedGraphs, export_onnx
from pipeline.deploy.parity import parity_report
from pipeline.deploy.runtime import OnnxPlanner

__all__ = ["ExportedGraphs", "OnnxPlanner", "export_onnx", "parity_report"]
