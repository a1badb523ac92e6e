"""The GPU check's parts on the CPU path: each part's record in the JSON, a failing part recorded with its error
while the next still runs, the kernel part saying why it did not run, and the export checked on onnxruntime's CPU
provider with the runtimes this machine lacks named with the reason."""

from __future__ import annotations

import json

import torch

from benchmarks import gpu_check


def test_every_part_is_recorded_and_a_failing_one_does_not_stop_the_rest(tmp_path, monkeypatch):
    def broken(device, model):
        raise RuntimeError("a part that breaks")

    monkeypatch.setitem(gpu_check.PARTS, "broken", broken)
    monkeypatch.setattr(gpu_check, "FRAMES", 2)
    out = tmp_path / "gpu_check.json"
    gpu_check.main(["--out", str(out), "--device", "cpu", "--parts",
                    "environment,broken,planner,fused_unmasking,onnxruntime,tensorrt"])
    report = json.loads(out.read_text())
    assert report["model"] == "tiny"
    assert report["broken"]["ok"] is False and "a part that breaks" in report["broken"]["failed"]
    assert report["environment"]["ok"] and report["environment"]["torch"] == torch.__version__
    planner = report["planner"]  # the CPU against itself: the same plans
    assert planner["ok"] and planner["goals_equal"] and planner["final_tokens_equal_share"] == 1.0
    assert "CUDA device" in report["fused_unmasking"]["not_run"]
    runtimes = report["onnxruntime"]
    cpu = runtimes["cpu"]
    assert cpu["parity"]["goal_from_prompt_graph"] and cpu["parity"]["final_plans_equal"] == 1.0
    assert cpu["parity_missed"] == [] and cpu["latency"]["full_ms"]["p50"] > 0
    assert set(runtimes) >= {"cpu", "cuda"} and set(report["tensorrt"]) >= {"ok", "tensorrt"}
    if not torch.cuda.is_available():
        assert runtimes["cuda"]["not_run"].startswith("CUDAExecutionProvider not available")
        assert report["tensorrt"]["tensorrt"]["not_run"].startswith("TensorRT not available")
    assert all(report[name]["seconds"] >= 0 for name in ("environment", "broken", "planner"))
