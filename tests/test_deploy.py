"""The ONNX export: the three graphs reproduce the torch planner's cached path (any batch, rows fanned out, with
and without route tokens; the prompt graph's goal logits those of torch's separate goal pass, the prefill graph's
K/V without them), plans decoded through onnxruntime equal the torch plans under both schedules, the latency
check runs full frames on the prompt graph and lite frames on the prefill graph, the parity report sees a mismatch
in full and lite frames, the runtimes this machine lacks are named with the reason, and the export stage writes
and logs what it says, then fails on a missed tolerance or latency budget."""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import types
from dataclasses import replace

import pytest
import torch

from pipeline.config import DEFAULT_PARAMS, DecodeConfig, ExportConfig, Schedule, load_config
from pipeline.decode.plan import plan
from pipeline.decode.protocol import goal_log_posterior
from pipeline.decode.schedules import StreamPlanner
from pipeline.deploy import OnnxPlanner, export_onnx, parity_report
from pipeline.deploy.checks import parity_misses
from pipeline.deploy.graphs import example_inputs
from pipeline.deploy.latency import latency_report
from pipeline.deploy.runtime import CPU, CUDA, TENSORRT, pick_runtime, runtimes
from pipeline.errors import ConfigError
from pipeline.model.planner import Planner
from pipeline.pdms.synthetic import straight_road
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
            ref = planner.encode_prompt(inputs)
            got, prefill = runtime.encode_prompt_with_goal(inputs), runtime.encode_prompt(inputs)
            for cache in (got, prefill):
                for a, b in zip(ref.keys + ref.values, cache.keys + cache.values):
                    torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-4)
                assert torch.equal(cache.prompt_valid, ref.prompt_valid) and not cache.prompt_valid.all()
            assert prefill.goal_logits is None  # the lite frame's prompt pass carries no masked block
            rows = torch.arange(scenes_).repeat_interleave(fan_out).flip(0)
            tokens = torch.randint(0, planner.tokenizer.mask_id + 1, (len(rows), ACTION_TOKENS),
                                   generator=torch.Generator().manual_seed(scenes_))
            want, logits = planner.action_logits(ref, tokens, rows), runtime.action_logits(got, tokens, rows)
            assert torch.equal(torch.isfinite(logits), torch.isfinite(want))  # -inf off each position's axis
            finite = torch.isfinite(want)
            torch.testing.assert_close(logits[finite], want[finite], atol=1e-4, rtol=1e-4)
            # the merged prefill + goal: the prompt graph's goal logits are torch's two-pass ones (prompt, then an
            # action pass over the fully masked block), and the goal posterior reads them
            masked = torch.full((scenes_, ACTION_TOKENS), planner.tokenizer.mask_id)
            two_pass = planner.action_logits(ref, masked)
            assert got.goal_logits.shape == two_pass.shape
            assert torch.equal(torch.isfinite(got.goal_logits), torch.isfinite(two_pass))
            finite = torch.isfinite(two_pass)
            torch.testing.assert_close(got.goal_logits[finite], two_pass[finite], atol=1e-4, rtol=1e-4)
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


def test_asd_streams_through_onnxruntime_equal_the_torch_streams(exported):
    """decode.schedule=asd picks the lite-step path of the exported planner as it does the torch planner's."""
    planner, out = exported
    runtime = OnnxPlanner.load(out, planner.spec, planner.tokenizer)
    road = straight_road(5.0)
    frames = [dataclasses.replace(road, meta={**road.meta, "log": "a", "ego_id": "1", "t0": 0.5 * k})
              for k in range(4)]
    inputs = example_inputs(planner, len(frames))
    asd = replace(DECODE, schedule=Schedule.asd)
    ref = StreamPlanner(planner, asd).plan(frames, planner.encode_prompt(inputs))
    got = StreamPlanner(runtime, asd).plan(frames, runtime.encode_prompt_with_goal(inputs))
    assert ref.kinds == got.kinds == ("full", "lite", "full", "lite")
    assert torch.equal(got.drafted, ref.drafted) and torch.equal(got.final, ref.final)


class _Counting(OnnxPlanner):
    """Records which prompt graph each frame runs."""

    calls: list[str]

    def encode_prompt(self, inputs):
        self.calls.append("prefill")
        return super().encode_prompt(inputs)

    def encode_prompt_with_goal(self, inputs):
        self.calls.append("prompt")
        return super().encode_prompt_with_goal(inputs)


def test_latency_runs_full_frames_on_the_prompt_graph_and_lite_frames_on_the_prefill_graph(exported):
    """A lite frame skips the decision (paper Table 4), so its prompt pass is the one without the goal."""
    planner, out = exported
    runtime = _Counting.load(out, planner.spec, planner.tokenizer)
    runtime.calls = []
    report = latency_report(runtime, example_inputs(planner, 2), DECODE, warmup=1, rounds=2)
    assert report["frames_per_kind"] == 4
    assert runtime.calls == ["prompt", "prefill"] * 5  # the warm-up frame pair, then 2 rounds x 2 scenes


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
    assert report["lite_prompt_kv_max_abs_diff"] < 1e-4
    assert report["goal_from_prompt_graph"] and report["goal_logits_max_abs_diff"] < 1e-4
    assert report["final_tokens_equal"] == report["drafted_tokens_equal"] == report["goals_equal"] == 1.0
    assert report["final_plans_equal"] == 1.0 and report["final_waypoint_max_diff_m"] == 0.0
    # the lite frame is checked whatever the schedule: one export serves both
    assert report["lite_action_logits_max_abs_diff"] < 1e-4 and report["lite_final_waypoint_max_diff_m"] == 0.0
    assert report["lite_drafted_tokens_equal"] == report["lite_final_tokens_equal"] == report["lite_plans_equal"] == 1
    assert parity_misses(report, ExportConfig(), "cpu") == []
    shifted = _Shifted.load(out, planner.spec, planner.tokenizer)
    bad = parity_report(planner, shifted, inputs, DECODE)
    assert bad["action_logits_max_abs_diff"] == pytest.approx(0.5, abs=1e-4)
    assert bad["lite_action_logits_max_abs_diff"] == pytest.approx(0.5, abs=1e-4)
    # the goal logits come from the prompt graph, not the shifted action graph; a constant shift leaves every
    # argmax unchanged
    assert bad["goal_logits_max_abs_diff"] < 1e-4 and bad["goal_log_posterior_max_abs_diff"] < 1e-4
    assert bad["final_tokens_equal"] == 1.0
    assert bad["lite_plans_equal"] == 1.0
    missed = parity_misses(bad, ExportConfig(), "cpu")
    assert len(missed) == 2 and all("over its tolerance export.parity_logits_max_abs_diff = 0.001" in m
                                    for m in missed)
    assert missed[0].startswith("parity action_logits_max_abs_diff = 0.5 on cpu")
    assert parity_misses({**report, "lite_plans_equal": 0.75}, ExportConfig(), "cpu") == [
        "parity lite_plans_equal = 0.75 on cpu, under its minimum export.parity_plans_equal_min = 1"]


def test_export_writes_whole_files_and_refuses_a_training_planner(exported, tmp_path):
    planner, out = exported
    assert sorted(p.name for p in out.iterdir()) == ["actions.onnx", "prefill.onnx", "prompt.onnx"]  # no .tmp
    with pytest.raises(ValueError, match="eval"):
        export_onnx(small_planner(tokens=SCENE_TOKENS).train(), tmp_path)


def test_a_planner_too_large_for_one_onnx_file_keeps_its_weights_beside_each_graph(monkeypatch, tmp_path):
    """The paper-size planner's fp32 weights pass onnx's 2 GB limit on one file; a small one stands in for it by
    lowering the limit. A later export that fits inline removes the weights files it no longer uses."""
    import onnx

    from pipeline.deploy import graphs

    planner = small_planner(tokens=SCENE_TOKENS)
    monkeypatch.setattr(graphs, "WEIGHTS_INLINE_MAX_BYTES", 0)
    files = export_onnx(planner, tmp_path)
    graph_names = ["actions.onnx", "prefill.onnx", "prompt.onnx"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(graph_names + [f"{g}.data" for g in graph_names])
    assert sorted(p.name for p in files.files) == sorted(p.name for p in tmp_path.iterdir())
    located = {entry.value for tensor in onnx.load(str(files.prompt), load_external_data=False).graph.initializer
               for entry in tensor.external_data if entry.key == "location"}
    assert located == {"prompt.onnx.data"}  # named relative to the graph, not the staging folder
    runtime = OnnxPlanner.load(tmp_path, planner.spec, planner.tokenizer)
    inputs = example_inputs(planner, 2)
    ref, got = plan(planner, inputs, DECODE), plan(runtime, inputs, DECODE)
    assert torch.equal(got.final_tokens, ref.final_tokens)
    monkeypatch.undo()
    export_onnx(planner, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == graph_names


def test_runtimes_this_machine_lacks_are_named_with_the_reason(monkeypatch, tmp_path):
    import onnxruntime

    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: ["CPUExecutionProvider"])
    monkeypatch.setitem(sys.modules, "tensorrt", None)  # `import tensorrt` raises ImportError
    found = runtimes(tmp_path)
    assert found[CPU].providers == ("CPUExecutionProvider",) and found[CPU].unavailable == ""
    assert found[CUDA].unavailable == ("CUDAExecutionProvider not available: onnxruntime has no CUDAExecutionProvider "
                                       "(its providers: CPUExecutionProvider)")
    assert found[TENSORRT].unavailable.startswith("TensorRT not available: import of tensorrt halted")
    assert found[CUDA].providers == found[TENSORRT].providers == ()
    assert pick_runtime("auto", found) is found[CPU]
    with pytest.raises(ConfigError, match="export.runtime=tensorrt: TensorRT not available: import of tensorrt"):
        pick_runtime(TENSORRT, found)
    # tensorrt imports, but there is no GPU
    monkeypatch.setitem(sys.modules, "tensorrt", types.ModuleType("tensorrt"))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert runtimes(tmp_path)[TENSORRT].unavailable == "TensorRT not available: no CUDA device"


def test_a_provider_onnxruntime_does_not_take_is_refused_not_replaced_by_the_cpu(exported):
    import onnxruntime

    if "CUDAExecutionProvider" in onnxruntime.get_available_providers() and torch.cuda.is_available():
        pytest.skip("this machine runs CUDAExecutionProvider")
    planner, out = exported
    with pytest.raises(RuntimeError, match="did not take CUDAExecutionProvider"):
        OnnxPlanner.load(out, planner.spec, planner.tokenizer, providers=("CUDAExecutionProvider",))


def test_export_settings_name_what_is_wrong_and_the_thor_recipe_carries_the_papers_targets():
    assert set(load_config([]).export.latency_budget_ms) == {"full", "lite", "average"}
    thor = load_config([str(DEFAULT_PARAMS.parent / "configs" / "thor.yaml")])
    assert thor.model.size == "paper" and thor.export.runtime == TENSORRT
    assert thor.export.latency_budget_ms == {"full": 41.1, "lite": 19.3, "average": 30.2}
    assert load_config(["export.latency_budget_ms.full=41.1"]).export.latency_budget_ms["full"] == 41.1
    for bad, key in (("export.latency_budget_ms.ful=1", "export.latency_budget_ms"),
                     ("export.latency_budget_ms.lite=0", "export.latency_budget_ms"),
                     ("export.runtime=trt", "export.runtime"), ("export.parity_plans_equal_min=1.5",
                                                                "export.parity_plans_equal_min")):
        with pytest.raises(ConfigError, match=key):
            load_config([bad])


def test_loading_checks_the_folder_and_the_models_route_setting(exported, tmp_path):
    planner, out = exported
    with pytest.raises(FileNotFoundError, match="prompt.onnx.*stages.export"):
        OnnxPlanner.load(tmp_path, planner.spec, planner.tokenizer)
    other = dataclasses.replace(planner.spec, route_points=0 if planner.spec.route_points else 4)
    with pytest.raises(ValueError, match="route_points"):
        OnnxPlanner.load(out, other, planner.tokenizer)
    import onnx  # a prompt graph from before the merged prefill + goal: no goal logits among its outputs

    stale = onnx.load(str(out / "prompt.onnx"))
    goal = next(o for o in stale.graph.output if o.name == "goal_logits")
    stale.graph.output.remove(goal)
    onnx.save(stale, str(tmp_path / "prompt.onnx"))
    shutil.copy(out / "actions.onnx", tmp_path / "actions.onnx")
    with pytest.raises(FileNotFoundError, match="prefill.onnx.*stages.export"):  # from before the prefill graph
        OnnxPlanner.load(tmp_path, planner.spec, planner.tokenizer)
    shutil.copy(out / "prefill.onnx", tmp_path / "prefill.onnx")
    with pytest.raises(ValueError, match="prompt.onnx: expected outputs.*goal_logits.*export again"):
        OnnxPlanner.load(tmp_path, planner.spec, planner.tokenizer)


def test_only_a_route_graph_needs_the_route_and_its_refusal_names_the_graph(exported):
    planner, out = exported
    runtime = OnnxPlanner.load(out, planner.spec, planner.tokenizer)
    inputs = replace(example_inputs(planner, 1), route=None)
    for encode, file in ((runtime.encode_prompt, "prefill.onnx"), (runtime.encode_prompt_with_goal, "prompt.onnx")):
        if planner.spec.route_points:
            with pytest.raises(ValueError, match=rf"{file}: the exported graph needs inputs \['route'\]"):
                encode(inputs)
        else:  # camera-only graphs take no route
            assert encode(inputs).batch_size == 1


# The tests judge no speed: budgets no frame misses, but for the one a test makes impossible.
ANY_SPEED = [f"export.latency_budget_ms.{kind}=1000000.0" for kind in ("full", "lite", "average")]
QUICK = ["export.latency_rounds=1", "export.latency_warmup=1", "export.runtime=cpu", *ANY_SPEED]


@pytest.fixture(scope="module")
def stage_files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stage")
    data, checkpoint = stage_inputs(tmp, 4)
    return tmp, [f"data.out={data}", f"export.checkpoint={checkpoint}"]


def test_stage_exports_a_checkpoint_checks_and_times_it_on_test_scenes_and_logs_to_mlflow(stage_files, capsys):
    from stages.export import main

    tmp_path, args = stage_files
    out, uri = tmp_path / "export", f"sqlite:///{tmp_path / 'mlruns.db'}"
    args = [*args, f"export.out={out}", f"tracking.tracking_uri={uri}", "export.runtime=cpu", *ANY_SPEED]
    main([*args, "export.check_scenes=8", "export.n_goals=2", "export.latency_rounds=2", "export.latency_warmup=1"])
    report = json.loads((out / "parity.json").read_text())
    assert report["scenes"] == 3 and report["n_goals"] == 2  # the test split holds 3 of the 4 scenes
    assert report["final_plans_equal"] == report["lite_plans_equal"] == 1.0 and report["missed"] == []
    assert report["bytes"] == {name: (out / name).stat().st_size for name in ("prompt.onnx", "prefill.onnx",
                                                                           "actions.onnx")}
    assert report["runtime"] == "cpu" and report["providers"] == ["CPUExecutionProvider"]
    latency = json.loads((out / "latency.json").read_text())
    assert latency["scenes"] == 3 and latency["frames_per_kind"] == 6 and latency["missed"] == []
    assert latency["judged_on"] == "p90" and latency["budget_ms"] == dict.fromkeys(("full", "lite", "average"), 1e6)
    for kind in ("full", "lite", "average"):
        assert set(latency[f"{kind}_ms"]) == {"p50", "p90", "p99", "mean"}
    assert latency["machine"]["cpus"] >= 1 and latency["runtimes"]["cpu"] == "available"
    err = capsys.readouterr().err
    for name in ("cuda", "tensorrt"):  # what this machine lacks is said, in the files and in the log
        reason = latency["runtimes"][name]
        assert reason == report["runtimes"][name] and (reason == "available" or f"{reason}\n" in err)

    import mlflow

    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(experiment_names=["reflectdrive2"])
    assert len(runs) == 1 and runs["tags.stage"][0] == "export" and runs["tags.runtime"][0] == "cpu"
    assert runs["metrics.export/final_tokens_equal"][0] == 1.0
    assert runs["metrics.export/latency/full_ms/p90"][0] == latency["full_ms"]["p90"]
    artifacts = {a.path for a in mlflow.MlflowClient().list_artifacts(runs["run_id"][0], "onnx")}
    assert artifacts == {"onnx/prompt.onnx", "onnx/prefill.onnx", "onnx/actions.onnx", "onnx/parity.json",
                         "onnx/latency.json"}

    capsys.readouterr()
    for bad in ("export.check_scenes=0", f"export.checkpoint={tmp_path / 'missing.ckpt'}"):
        with pytest.raises(SystemExit) as stop:
            main([*args, bad])
        assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "export.check_scenes" in err and "missing.ckpt: no such checkpoint" in err


def test_stage_fails_on_a_missed_latency_budget_after_writing_the_figures(stage_files, capsys):
    from stages.export import main

    tmp_path, args = stage_files
    out = tmp_path / "over_budget"
    with pytest.raises(SystemExit) as stop:
        main([*args, *QUICK, f"export.out={out}", f"tracking.tracking_uri=sqlite:///{tmp_path / 'budget.db'}",
              "export.latency_scenes=2", "export.latency_budget_ms.full=0.001"])
    assert stop.value.code == 1
    latency = json.loads((out / "latency.json").read_text())
    assert latency["scenes"] == 2 and latency["frames_per_kind"] == 2
    value = latency["full_ms"]["p90"]
    want = f"latency full_ms.p90 = {value:.3g} ms on cpu, over its budget export.latency_budget_ms.full = 0.001 ms"
    assert latency["missed"] == [want] and f"error: {want}\n" in capsys.readouterr().err
    assert json.loads((out / "parity.json").read_text())["missed"] == []


def test_stage_fails_on_a_missed_parity_tolerance_after_writing_the_figures(stage_files, capsys, monkeypatch):
    import pipeline.deploy
    from stages.export import main

    monkeypatch.setattr(pipeline.deploy, "OnnxPlanner", _Shifted)  # logits off by 0.5: a broken export
    tmp_path, args = stage_files
    out = tmp_path / "off_tolerance"
    with pytest.raises(SystemExit) as stop:
        main([*args, *QUICK, f"export.out={out}", f"tracking.tracking_uri=sqlite:///{tmp_path / 'parity.db'}"])
    assert stop.value.code == 1
    parity = json.loads((out / "parity.json").read_text())
    assert parity["action_logits_max_abs_diff"] == pytest.approx(0.5, abs=1e-4)
    assert [m.split(" = ")[0] for m in parity["missed"]] == ["parity action_logits_max_abs_diff",
                                                             "parity lite_action_logits_max_abs_diff"]
    err = capsys.readouterr().err
    assert "error: parity action_logits_max_abs_diff = 0.5 on cpu, over its tolerance " \
           "export.parity_logits_max_abs_diff = 0.001; parity lite_action_logits_max_abs_diff" in err
    assert json.loads((out / "latency.json").read_text())["missed"] == []
