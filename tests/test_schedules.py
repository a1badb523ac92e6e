"""Decode schedules over streams of frames: draft_edit plans every frame full, exactly as plan_cached does; asd
alternates full and lite frames along each ego's stream (in a batch or across batches, gaps and new streams start
full), and a lite frame carries its ego's previous plan; the record is the same for both kinds."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.config import FULL, LITE, Schedule
from pipeline.decode.asd import carry_plan, lite_tokens
from pipeline.decode.plan import plan_cached
from pipeline.decode.schedules import StreamPlanner
from pipeline.pdms.synthetic import straight_road
from tests.factories import GREEDY, random_inputs, small_planner

ASD = replace(GREEDY, schedule=Schedule.asd)


def frame(log: str, ego: str, t0: float, moved: float = 0.0):
    """A frame whose previous ego pose (0.5 s earlier) lies `moved` metres behind."""
    s = straight_road(5.0, ())
    history = s.ego_history.copy()
    history[-2, :3] = [-moved, 0.0, 0.0]
    return replace(s, ego_history=history, meta={**s.meta, "log": log, "ego_id": ego, "t0": t0})


def stream(*frames):
    planner = small_planner()
    return planner, planner.encode_prompt(random_inputs(planner, len(frames)))


def test_asd_alternates_along_each_egos_stream_and_restarts_after_a_gap():
    frames = [frame("a", "1", 1.0), frame("a", "1", 1.5), frame("a", "2", 1.5), frame("a", "1", 2.0),
              frame("b", "1", 1.5), frame("a", "2", 2.0), frame("a", "1", 2.5), frame("a", "1", 3.5),
              frame("a", "1", 4.0), frame("a", "1", 3.0)]
    planner = small_planner()
    kinds = StreamPlanner(planner, ASD).kinds(frames)
    # a/1: 1.0 full, 1.5 lite, 2.0 full, 2.5 lite, (gap) 3.5 full, 4.0 lite, then 3.0 comes late: full
    assert kinds == [FULL, LITE, FULL, FULL, FULL, LITE, LITE, FULL, LITE, FULL]
    assert StreamPlanner(planner, GREEDY).kinds(frames) == [FULL] * len(frames)


def test_the_alternation_carries_over_from_one_batch_to_the_next():
    frames = [frame("a", "1", 0.5 * k) for k in range(6)]
    planner = small_planner()
    whole = StreamPlanner(planner, ASD)
    one_batch = whole.plan(frames, planner.encode_prompt(random_inputs(planner, 6))).kinds
    split = StreamPlanner(planner, ASD)
    inputs = random_inputs(planner, 6)
    kinds = []
    for rows in ([0, 1, 2], [3, 4, 5]):
        sub = type(inputs)(inputs.cameras[rows], inputs.instruction[rows], inputs.ego[rows])
        kinds += split.plan([frames[i] for i in rows], planner.encode_prompt(sub)).kinds
    assert one_batch == tuple(kinds) == (FULL, LITE) * 3


def test_full_frames_are_the_plans_of_plan_cached():
    frames = [frame("a", "1", 1.0), frame("b", "1", 1.0), frame("a", "1", 1.5)]
    planner, cache = stream(*frames)
    got = StreamPlanner(planner, ASD).plan(frames, cache)
    ref = plan_cached(planner, cache.select(torch.tensor([0, 1])), ASD)
    assert got.kinds == (FULL, FULL, LITE)
    assert torch.equal(got.final[:2], ref.final_tokens[:, :, 0])
    assert torch.equal(got.drafted[:2], ref.drafted_tokens[:, :, 0])
    assert torch.equal(got.valid[:2], ref.goals.valid)
    assert got.valid[2].tolist() == [True, False, False]  # a lite frame's one plan, in slot 0


def test_a_lite_frame_carries_its_egos_previous_plan_into_its_own_frame():
    frames = [frame("a", "1", 1.0), frame("a", "1", 1.5, moved=2.0)]
    planner, cache = stream(*frames)
    sure = replace(ASD, edit_threshold=0.0)  # AutoEdit commits nothing: the lite plan is the carried plan
    got = StreamPlanner(planner, sure).plan(frames, cache)
    previous = planner.tokenizer.detokenize(got.final[0, 0])
    carried = carry_plan(previous[None], torch.tensor([[-2.0, 0.0, 0.0]]))
    assert torch.equal(got.final[1, 0, :14], lite_tokens(planner.tokenizer, carried)[0, :14])
    assert torch.equal(got.drafted[1, 0, :14], got.final[1, 0, :14])
    assert torch.allclose(got.goals_xy[1, 0], planner.tokenizer.detokenize(got.final[1, 0])[-1])


@pytest.mark.parametrize("schedule", [GREEDY, ASD])
def test_every_frame_gets_concrete_tokens_in_every_slot(schedule):
    frames = [frame("a", "1", 0.5 * k) for k in range(4)]
    planner, cache = stream(*frames)
    got = StreamPlanner(planner, schedule).plan(frames, cache)
    assert got.final.shape == got.drafted.shape == (4, schedule.n_goals, 16)
    assert not (got.final == planner.tokenizer.mask_id).any() and got.valid[:, 0].all()
    assert np.isfinite(got.goals_xy.numpy()).all()
