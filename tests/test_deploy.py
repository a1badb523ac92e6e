"""The ONNX export: the two graphs reproduce the torch planner's cached path (any batch, rows fanned out, with
and without route tokens), plans decoded through onnxruntime equal the torch plans, the parity report sees a
mismatch, and the export stage writes and logs what it says."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import replace

import pytest
import torch

from pipeline.config import DecodeConfig
from pipeline.decode.plan import plan
from pipeline.decode.protocol import goal_log_posterior
from pipeline.deploy import OnnxPlanner, export_onnx, parity_report
from pipeline.deploy.graphs import example_inputs
from pipeline.model.planner import Planner
from pipeline.tokens import ACTION_TOKENS
from tests.factories import SCENE_TOKENS, small_planner, stage_inputs

DECODE = DecodeConfig(n_goals=3, top_k=64, nms_radius_m=1.2, s_draft=3, k_edit=2, edit_threshold=0.9)


def route_planner() -> Planner:
    torch.manual_seed(1)
    planner = small_planner(tokens=SCENE_TOKENS)
    spec = dataclasses.replace(planner.spec, route_points=4)
    return Planner(spec, planner.tokenizer).eval()


@pytest.fixture(scope="module", params=["camera_only", "route_tokens"])
def exported(request, tmp_path_factory):
    planner = small_planner(tokens=SCENE_TOKENS) if request.param == "camera_only" else route_planner()
    out = tmp_path_factory.mktemp(request.param)
    export_onnx(planner, out)
    return planner, out


def test_graphs_give_the_planners_kv_and_logits_for_any_batch_and_row_map(exported):
    planner, out = exported
    runtime = OnnxPlanner.load(out, planner.spec, planner.tokenizer)
    with torch.no_grad():
        for scenes_, fan_out in ((1, 1), (3, 4)):  # traced with 2 scenes x 3 rows each
            inputs = example_inputs(planner, scenes_)
            inputs = replace(inputs, instruction=inputs.instruction.index_fill(1, torch.tensor([4, 5]), 0))  # padding
            ref, got = planner.encode_prompt(inputs), runtime.encode_prompt(inputs)
            for a, b in zip(ref.keys + ref.values, got.keys + got.values):
                torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-4)
            assert torch.equal(got.prompt_valid, ref.prompt_valid) and not got.prompt_valid.all()
            rows = torch.arange(scenes_).repeat_interleave(fan_out).flip(0)
            tokens = torch.randint(0, planner.tokenizer.mask_id + 1, (len(rows), ACTION_TOKENS),
                                   generator=torch.Generator().manual_seed(scenes_))
            want, logits = planner.action_logits(ref, tokens, rows), runtime.action_logits(got, tokens, rows)
            assert torch.equal(torch.isfinite(logits), torch.isfinite(want))  # -inf off each position's axis
            finite = torch.isfinite(want)
            torch.testing.assert_close(logits[finite], want[finite], atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(goal_log_posterior(runtime, got).exp(), goal_log_posterior(planner, ref).exp(),
                                       atol=1e-5, rtol=1e-3)


def test_plans_through_onnxruntime_equal_the_torch_plans(exported):
    planner, out = exported
    runtime = OnnxPlanner.load(out, planner.spec, planner.tokenizer, threads=1)
    inputs = example_inputs(planner, 4)
    ref, got = plan(planner, inputs, DECODE, drafts_per_goal=2), plan(runtime, inputs, DECODE, drafts_per_goal=2)
    assert torch.equal(got.goals.tokens, ref.goals.tokens) and torch.equal(got.goals.valid, ref.goals.valid)
    assert torch.equal(got.drafted_tokens, ref.drafted_tokens) and torch.equal(got.final_tokens, ref.final_tokens)
    assert ref.final_tokens.shape == (4, 3, 2, ACTION_TOKENS)


class _Shifted(OnnxPlanner):
    """A runtime whose logits are off by a constant: what a broken export would look like."""

    def action_logits(self, cache, action_tokens, rows=None):
        return super().action_logits(cache, action_tokens, rows) + 0.5


def test_parity_report_measures_the_gap_and_sees_a_mismatch(exported):
    planner, out = exported
    inputs = example_inputs(planner, 3)
    report = parity_report(planner, OnnxPlanner.load(out, planner.spec, planner.tokenizer), inputs, DECODE)
    assert report["scenes"] == 3 and report["n_goals"] == 3 and report["same_vocabulary_support"]
    assert report["action_logits_max_abs_diff"] < 1e-4 and report["prompt_kv_max_abs_diff"] < 1e-4
    assert report["final_tokens_equal"] == report["drafted_tokens_equal"] == report["goals_equal"] == 1.0
    assert report["final_waypoint_max_diff_m"] == 0.0 and "lite_final_tokens_equal" not in report
    asd = parity_report(planner, OnnxPlanner.load(out, planner.spec, planner.tokenizer), inputs,
                        replace(DECODE, schedule="asd"))
    assert asd["schedule"] == "asd" and asd["lite_final_tokens_equal"] == 1.0
    shifted = _Shifted.load(out, planner.spec, planner.tokenizer)
    bad = parity_report(planner, shifted, inputs, DECODE)
    assert bad["action_logits_max_abs_diff"] == pytest.approx(0.5, abs=1e-4)
    # a constant shift leaves log-softmaxed goal posteriors and every argmax unchanged
    assert bad["goal_log_posterior_max_abs_diff"] < 1e-4 and bad["final_tokens_equal"] == 1.0


def test_export_writes_whole_files_and_refuses_a_training_planner(exported, tmp_path):
    planner, out = exported
    assert sorted(p.name for p in out.iterdir()) == ["actions.onnx", "prompt.onnx"]  # no .tmp left behind
    with pytest.raises(ValueError, match="eval"):
        export_onnx(small_planner(tokens=SCENE_TOKENS).train(), tmp_path)


def test_loading_checks_the_folder_and_the_models_route_setting(exported, tmp_path):
    planner, out = exported
    with pytest.raises(FileNotFoundError, match="prompt.onnx.*stages.export"):
        OnnxPlanner.load(tmp_path, planner.spec, planner.tokenizer)
    other = dataclasses.replace(planner.spec, route_points=0 if planner.spec.route_points else 4)
    with pytest.raises(ValueError, match="route_points"):
        OnnxPlanner.load(out, other, planner.tokenizer)


def test_stage_exports_a_checkpoint_checks_it_on_test_scenes_and_logs_to_mlflow(tmp_path, capsys):
    from stages.export import main

    data, checkpoint = stage_inputs(tmp_path, 4)
    out, uri = tmp_path / "export", f"sqlite:///{tmp_path / 'mlruns.db'}"
    args = [f"data.out={data}", f"export.checkpoint={checkpoint}", f"export.out={out}", f"tracking.tracking_uri={uri}"]
    main([*args, "export.check_scenes=8", "export.n_goals=2"])
    report = json.loads((out / "parity.json").read_text())
    assert report["scenes"] == 3 and report["n_goals"] == 2  # the test split holds 3 of the 4 scenes
    assert report["final_tokens_equal"] == 1.0
    assert report["bytes"]["prompt.onnx"] == (out / "prompt.onnx").stat().st_size

    import mlflow

    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(experiment_names=["reflectdrive2"])
    assert len(runs) == 1 and runs["tags.stage"][0] == "export"
    assert runs["metrics.export/final_tokens_equal"][0] == 1.0
    artifacts = {a.path for a in mlflow.MlflowClient().list_artifacts(runs["run_id"][0], "onnx")}
    assert artifacts == {"onnx/prompt.onnx", "onnx/actions.onnx", "onnx/parity.json"}

    capsys.readouterr()
    for bad in ("export.check_scenes=0", f"export.checkpoint={tmp_path / 'missing.ckpt'}"):
        with pytest.raises(SystemExit) as stop:
            main([*args, bad])
        assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "export.check_scenes" in err and "missing.ckpt: no such checkpoint" in err
