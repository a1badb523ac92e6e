"""Left-right mirror augmentation: an involution that flips every geometric field, swaps the instruction's and
the command's sides, and whose camera flip is the render of the mirrored world; training batches mirror a seeded
share of samples, the same ones after a resume, and refuse a rig that is not symmetric."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from data_prep.cameras import CameraFrame, render_cameras
from pipeline.config import RenderConfig
from pipeline.errors import ConfigError
from pipeline.pdms.synthetic import busy_road
from pipeline.scene import COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT, Lane, MapData, MapPolygon
from pipeline.training.batches import TrainBatches
from pipeline.training.fit import train_sft
from pipeline.training.mirror import mirror_sample, mirror_some, symmetric_rig
from tests.factories import driving_sample, small_config, training_samples, write_shards


def _same(a, b) -> None:
    for name in ("ego_history", "expert", "cameras"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.command, a.instruction) == (b.command, b.instruction)
    assert np.array_equal(a.agents.states, b.agents.states) and a.agents.tokens == b.agents.tokens
    assert np.array_equal(a.map.route, b.map.route) and a.map.route_lane_ids == b.map.route_lane_ids
    assert a.map.red_lights == b.map.red_lights
    for p, q in zip(a.map.polygons, b.map.polygons, strict=True):
        assert (p.id, p.type) == (q.id, q.type) and np.array_equal(p.exterior, q.exterior)
    for p, q in zip(a.map.lanes, b.map.lanes, strict=True):
        assert (p.id, p.left, p.right, p.successors) == (q.id, q.left, q.right, q.successors)
        assert np.array_equal(p.centerline, q.centerline)


def test_mirroring_twice_gives_the_sample_back_and_keeps_its_key():
    s = busy_road(3, n_objects=10)
    s = replace(s, cameras=np.random.default_rng(0).integers(0, 256, (2, 3, 8, 16, 3), dtype=np.uint8))
    s.map.red_lights = ["lane_1"]
    once, twice = mirror_sample(s), mirror_sample(mirror_sample(s))
    _same(twice, s)
    assert once.meta["mirrored"] and not twice.meta["mirrored"] and once.key == s.key
    assert not np.array_equal(once.agents.states, s.agents.states) and once.map.red_lights == ["lane_1"]


def test_every_field_is_reflected_in_the_ego_axis_by_hand():
    base = driving_sample(1, "train")
    lane = Lane("a", np.array([[0, 1], [10, 2]], np.float32), ["b"], left="l", right="r", speed_limit=13.0)
    s = replace(base, command=COMMAND_LEFT, instruction="Change lanes to the left, then turn right at the ramp",
                ego_history=np.tile(np.array([1, 2, 0.3, 4, 0.5, 0.6, 0.7], np.float32), (4, 1)),
                expert=np.tile(np.array([5, -1, -0.2], np.float32), (8, 1)),
                map=MapData([MapPolygon("r", "ROADBLOCK", np.array([[0, 1], [5, 3], [0, 4]], np.float32))], [lane],
                            np.array([[0, 0.5], [20, 1.5]], np.float32), ["a"]))
    m = mirror_sample(s)
    assert np.allclose(m.ego_history, [[1, -2, -0.3, 4, -0.5, 0.6, -0.7]] * 4)
    assert np.allclose(m.expert, [[5, 1, 0.2]] * 8)
    assert m.command == COMMAND_RIGHT and m.instruction == "Change lanes to the right, then turn left at the ramp"
    assert mirror_sample(replace(s, command=COMMAND_STRAIGHT)).command == COMMAND_STRAIGHT
    assert np.allclose(m.map.polygons[0].exterior, [[0, -1], [5, -3], [0, -4]])
    (ml,) = m.map.lanes
    assert np.allclose(ml.centerline, [[0, -1], [10, -2]]) and (ml.left, ml.right) == ("r", "l")
    assert ml.successors == ["b"] and ml.speed_limit == 13.0
    assert np.allclose(m.map.route, [[0, -0.5], [20, -1.5]])
    assert np.array_equal(m.cameras, s.cameras[:, ::-1, :, ::-1])  # right-front first, each image flipped


def _frames(sample) -> list[CameraFrame]:
    a = sample.agents
    boxes = np.c_[a.states[:, 0, :3], a.size].astype(np.float64)
    poses = [sample.ego_history[-2, :3], sample.ego_history[-1, :3]]  # t0 - 0.5 s, t0
    return [CameraFrame(np.asarray(p, np.float64), boxes, a.types.copy()) for p in poses]


def test_the_camera_flip_is_the_render_of_the_mirrored_world():
    cfg = RenderConfig(width=64, height=32)
    s = busy_road(5, n_objects=14, lanes=3)
    s = replace(s, ego_history=s.ego_history.copy())
    s.ego_history[-2, 1:3] = [0.4, 0.05]  # an ego that drifted and turned: nothing symmetric to hide behind
    s = replace(s, cameras=render_cameras(s.map, _frames(s), cfg))
    m = mirror_sample(s)
    rendered = render_cameras(m.map, _frames(m), cfg)
    def off(images):  # mean absolute difference and the share of pixels off by more than 8 levels
        d = np.abs(rendered.astype(int) - images.astype(int))
        return d.mean(), (d.max(-1) > 8).mean()

    flipped, unflipped, swapped_only = off(m.cameras), off(s.cameras), off(s.cameras[:, ::-1])
    # the same image up to edge pixels (Pillow's polygon fill is not mirror-symmetric at pixel ties); the
    # unmirrored cameras, or the cameras swapped but not flipped, are ten times further off
    assert flipped[0] < 2.5 and flipped[1] < 0.06
    assert unflipped[0] > 5 * flipped[0] and swapped_only[0] > 5 * flipped[0] and unflipped[1] > 0.25


def test_symmetric_rig_and_seeded_draws():
    assert symmetric_rig([55.0, 0.0, -55.0]) and symmetric_rig([30.0, -30.0]) and not symmetric_rig([55.0, 0.0, -50.0])
    samples = [driving_sample(i, "train") for i in range(40)]
    a, b = mirror_some(samples, 0.5, 0, 7), mirror_some(samples, 0.5, 0, 7)
    flags = [s.meta.get("mirrored", False) for s in a]
    assert flags == [s.meta.get("mirrored", False) for s in b] and 5 < sum(flags) < 35
    assert flags != [s.meta.get("mirrored", False) for s in mirror_some(samples, 0.5, 0, 8)]
    assert mirror_some(samples, 0.0, 0, 7) is samples
    assert all(s.meta["mirrored"] for s in mirror_some(samples, 1.0, 0, 7))


@pytest.fixture(scope="module")
def mirror_data(tmp_path_factory):
    def write(yaws):
        return write_shards(tmp_path_factory.mktemp("shards"), training_samples(),
                            config={"data": {"render": {"enabled": True, "camera_yaws_deg": yaws}}})

    return write([55.0, 0.0, -55.0]), write([50.0, 0.0, -55.0])


def _config(data, tmp_path, *overrides):
    base = [f"data.out={data}", f"train.out={tmp_path}", "train.batch_size=4", "train.num_workers=0",
            "train.shuffle_buffer=8", "loss.use_field=false", "train.accelerator=cpu", "train.devices=1",
            "train.max_steps=2"]
    return small_config(*base, *overrides)


def _batches(cfg, data, start, n):
    it = iter(TrainBatches(cfg, str(data), start))
    return [next(it) for _ in range(n)]


def test_training_batches_mirror_a_seeded_share_and_resume_with_the_same_draws(mirror_data, tmp_path):
    symmetric, _ = mirror_data
    plain = _batches(_config(symmetric, tmp_path), symmetric, 0, 6)
    mixed = _batches(_config(symmetric, tmp_path, "train.mirror_prob=0.5"), symmetric, 0, 6)
    assert [b.keys for b in mixed] == [b.keys for b in plain]  # same samples, same order
    flipped = []
    for p, m in zip(plain, mixed):
        for i in range(4):  # a mirrored row: its cameras swapped and flipped, its expert's y negated
            mirrored = torch.equal(m.inputs.cameras[i], p.inputs.cameras[i].flip(1).flip(3))
            assert mirrored or torch.equal(m.inputs.cameras[i], p.inputs.cameras[i])
            want = p.targets.expert_xy[i] * torch.tensor([1.0, -1.0]) if mirrored else p.targets.expert_xy[i]
            torch.testing.assert_close(m.targets.expert_xy[i], want)
            flipped.append(mirrored)
    assert 0 < sum(flipped) < len(flipped)
    resumed = _batches(_config(symmetric, tmp_path, "train.mirror_prob=0.5"), symmetric, 3, 3)
    for a, b in zip(resumed, mixed[3:]):
        assert a.keys == b.keys and torch.equal(a.inputs.cameras, b.inputs.cameras)
        assert torch.equal(a.targets.tokens, b.targets.tokens)


def test_an_asymmetric_rig_or_a_bad_probability_is_refused(mirror_data, tmp_path):
    symmetric, asymmetric = mirror_data
    with pytest.raises(ConfigError, match="camera_yaws_deg.*symmetric"):
        TrainBatches(_config(asymmetric, tmp_path, "train.mirror_prob=0.5"), str(asymmetric))
    TrainBatches(_config(asymmetric, tmp_path), str(asymmetric))  # no mirroring, no check
    with pytest.raises(ConfigError, match="mirror_prob.*\\[0, 1\\]"):
        train_sft(_config(symmetric, tmp_path, "train.mirror_prob=1.5"), tracking=False)
