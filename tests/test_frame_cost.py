"""A frame's counted cost against hand-computed FLOPs and bytes (a linear layer, a convolution, attention, views
not counted as ops), the roofline taking the slower of compute and memory, and the compiled cached path planning
exactly what the torch planner plans, each pass captured whole (no graph breaks)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pipeline.config import DecodeConfig
from pipeline.decode.plan import plan, plan_cached
from pipeline.deploy.compiled import CompiledPlanner
from pipeline.deploy.cost import Accelerator, FrameCost, counted
from pipeline.deploy.graphs import example_inputs
from tests.factories import SCENE_TOKENS, small_planner


def test_products_are_counted_by_their_formulas_and_views_are_not_ops():
    g = torch.Generator().manual_seed(0)
    linear, x = torch.nn.Linear(64, 32), torch.randn(5, 7, 64, generator=g)
    result, cost, ms = counted(lambda: linear(x).view(35, 32).t())
    assert result.shape == (32, 35) and ms > 0
    assert cost.flops == 2 * 35 * 64 * 32
    assert cost.bytes == 2 * (35 * 64 + 64 * 32 + 32 + 35 * 32)  # input, weight, bias, output at bf16
    assert cost.ops == 1  # one product; the view and the transpose launch nothing
    conv, images = torch.nn.Conv2d(3, 8, kernel_size=4, stride=4), torch.randn(2, 3, 16, 16, generator=g)
    assert counted(lambda: conv(images))[1].flops == 2 * (2 * 8 * 4 * 4) * (3 * 4 * 4)
    q, k = torch.randn(1, 2, 5, 8, generator=g), torch.randn(1, 2, 9, 8, generator=g)
    mask = torch.ones(1, 1, 5, 9, dtype=torch.bool)
    attention = counted(lambda: F.scaled_dot_product_attention(q, k, k, attn_mask=mask))[1]
    assert attention.flops == 2 * (2 * 5 * 9 * 8) * 2  # Q K^T, then the weights times V


def test_the_roofline_is_the_slower_of_compute_and_memory():
    chip = Accelerator("chip", flops_per_s=1e12, bytes_per_s=1e9, source="test")
    assert FrameCost(flops=2e9, bytes=1e6, ops=1).roofline_ms(chip) == 2.0  # compute-bound
    assert FrameCost(flops=1e6, bytes=3e6, ops=1).roofline_ms(chip) == 3.0  # memory-bound


def test_the_compiled_cached_path_plans_what_the_planner_plans():
    planner = small_planner(tokens=SCENE_TOKENS)
    inputs = example_inputs(planner, 2)
    decode = DecodeConfig(n_goals=3, top_k=64, nms_radius_m=1.2, s_draft=3, k_edit=2, edit_threshold=0.9,
                          greedy=True)
    # the eager backend traces each pass as torch.compile does (fullgraph: no graph break), without compiling
    compiled = CompiledPlanner(planner, backend="eager", fullgraph=True)
    with torch.no_grad():
        ref = plan(planner, inputs, decode)
        merged = plan_cached(compiled, compiled.encode_prompt_with_goal(inputs), decode)  # a full frame
        prefill = compiled.encode_prompt(inputs)  # a lite frame's prompt pass: no goal logits
        alone = plan_cached(compiled, prefill, decode)
    assert prefill.goal_logits is None
    for got in (merged, alone):
        assert torch.equal(got.goals.tokens, ref.goals.tokens) and torch.equal(got.final_tokens, ref.final_tokens)
