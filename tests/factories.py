"""What many tests build, in one place: one small model, planners of it, random prompt inputs, driving samples
and shard folders of them, a planner checkpoint, and settings for the small model.

The small model is the `tiny` preset cut down to two layers of width 32 over 16 x 32 camera images: a forward
pass takes milliseconds on one CPU thread.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from data_prep import shards
from pipeline.config import Config, DecodeConfig, ModelConfig, TokenConfig, load_config, to_dict
from pipeline.model.inputs import PAD, PlannerInputs
from pipeline.model.planner import Planner, build_planner
from pipeline.pdms.synthetic import ObjectSpec, busy_road, straight_road
from pipeline.scene import AGENT_FRAMES, AGENT_TYPES, POLYGON_TYPES, Agents, Lane, MapData, MapPolygon, Sample
from pipeline.tokens import TrajectoryTokenizer

SMALL_MODEL = ModelConfig(d_model=32, n_layers=2, n_heads=4, ffn_hidden=64, action_ffn_hidden=16, vit_d_model=16,
                          vit_layers=1, vit_heads=2, vit_ffn_hidden=32, patch_size=8, camera_pool=2, image_height=16,
                          image_width=32, instruction_tokens=6)
IMAGE = (SMALL_MODEL.image_height, SMALL_MODEL.image_width)
# A compact grid for decoding tests (16 x bins, 8 y bins), and one with room for driving samples.
SMALL_TOKENS = TokenConfig(x_min=-2.0, x_max=6.0, y_min=-2.0, y_max=2.0, resolution=0.5)
ROAD_TOKENS = TokenConfig(x_min=-4.0, x_max=36.0, y_min=-10.0, y_max=10.0, resolution=0.5)
# Room for the synthetic roads of pipeline.pdms.synthetic (road_scenes).
SCENE_TOKENS = TokenConfig(x_min=-6.0, x_max=60.0, y_min=-8.0, y_max=8.0, resolution=0.5)
# A 4 s plan at up to 14 m/s on 1 m bins, for the RL tests (rl_config).
RL_TOKENS = TokenConfig(x_min=-4.0, x_max=60.0, y_min=-8.0, y_max=8.0, resolution=1.0)
GREEDY = DecodeConfig(n_goals=3, top_k=24, nms_radius_m=1.2, s_draft=3, k_edit=2, edit_threshold=0.9)


def settings(model: ModelConfig = SMALL_MODEL, tokens: TokenConfig = ROAD_TOKENS) -> list[str]:
    """`key=value` overrides that give a Config this model and token grid."""
    values = {**{f"model.{k}": v for k, v in to_dict(model).items() if v is not None},
              **{f"tokens.{k}": v for k, v in to_dict(tokens).items()}}
    return [f"{k}={v}" for k, v in values.items()]


def small_config(*overrides: str, tokens: TokenConfig = ROAD_TOKENS) -> Config:
    """The schema's defaults (params.yaml not read) with the small model, `tokens` and `overrides`."""
    return load_config([*settings(tokens=tokens), *overrides], path=None)


def rl_config(*overrides: str) -> Config:
    """small_config on RL_TOKENS with 2 goals x 2 drafts per scene, a 32-cell goal pool, 3 drafting steps and
    2 AutoEdit rounds."""
    return small_config("decode.top_k=32", "decode.s_draft=3", "decode.k_edit=2", "decode.edit_threshold=0.9",
                        "rl.n_goals=2", "rl.drafts_per_goal=2", *overrides, tokens=RL_TOKENS)


def small_planner(seed: int = 0, tokens: TokenConfig = SMALL_TOKENS, **spec_changes) -> Planner:
    """A freshly initialised small planner (weights from `seed`) in eval mode; `spec_changes` change its spec."""
    torch.manual_seed(seed)
    spec = dataclasses.replace(SMALL_MODEL.spec(), **spec_changes)
    return Planner(spec, TrajectoryTokenizer(tokens)).eval()


def config_planner(cfg: Config, seed: int = 0) -> Planner:
    """The planner a Config builds, initialised from `seed`, in eval mode."""
    torch.manual_seed(seed)
    return build_planner(cfg).eval()


def random_inputs(planner: Planner, b: int, seed: int = 0) -> PlannerInputs:
    """Random prompt inputs for `planner`: each row with a different amount of instruction padding."""
    g = torch.Generator().manual_seed(seed)
    s = planner.spec
    words = torch.randint(2, 20, (b, s.instruction_tokens), generator=g)
    words[torch.arange(s.instruction_tokens)[None] >= (torch.arange(b) % s.instruction_tokens + 1)[:, None]] = PAD
    return PlannerInputs(
        cameras=torch.randint(0, 256, (b, 2, 3, s.image_height, s.image_width, 3), generator=g, dtype=torch.uint8),
        instruction=words, ego=torch.randn(b, 4, 10, generator=g))


def driving_sample(i: int, split: str = "train") -> Sample:
    """A plausible planning frame for the small model: the ego at 2-5 m/s on a straight road, its expert gently
    curving (index i sets speed and curvature), random 16 x 32 cameras, log i // 3."""
    rng = np.random.default_rng(i)
    speed, curve = 2.0 + 0.5 * (i % 7), 0.02 * ((i % 5) - 2)
    t = 0.5 * np.arange(1, 9)
    heading = curve * speed * t
    xy = np.stack([speed * t, 0.5 * curve * (speed * t) ** 2], 1)
    road = np.array([[-50, -4], [100, -4], [100, 4], [-50, 4]], np.float32)
    return Sample(
        ego_history=np.c_[np.zeros((4, 3)), np.full((4, 1), speed), np.zeros((4, 3))].astype(np.float32),
        command=1, instruction="keep lane" if i % 2 else "turn left at the intersection",
        expert=np.c_[xy, heading].astype(np.float32), agents=Agents.empty(),
        map=MapData([MapPolygon("r", "ROADBLOCK", road)], [], np.array([[-50, 0], [100, 0]], np.float32), []),
        cameras=rng.integers(0, 256, (2, 3, *IMAGE, 3), dtype=np.uint8),
        meta={"source": "test", "log": f"log{i // 3}", "ego_id": str(i), "t0": float(i), "split": split},
    )


def road_scenes(n: int) -> list[Sample]:
    """n synthetic road scenes for scoring (pipeline.pdms.synthetic: straight roads with a lead vehicle and busy
    roads, alternating), each in its own log, with random 16 x 32 cameras."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        s = busy_road(i, n_objects=12) if i % 2 else straight_road(8.0, (ObjectSpec(30.0, 0.0, vx=4.0),), lanes=2)
        out.append(dataclasses.replace(s, cameras=rng.integers(0, 256, (2, 3, *IMAGE, 3), dtype=np.uint8),
                                       meta={**s.meta, "log": f"{s.meta['log']}_{i}"}))
    return out


TRAIN_SAMPLES, TEST_SAMPLES, PER_SHARD = 12, 6, 4  # training_samples(): 3 train shards, 2 test shards


def training_samples() -> list[Sample]:
    """driving_sample 0 ... 17: the first TRAIN_SAMPLES in the train split, the rest in test."""
    return [driving_sample(i, "train" if i < TRAIN_SAMPLES else "test") for i in range(TRAIN_SAMPLES + TEST_SAMPLES)]


def source_samples(source: str, n_train: int, n_test: int = 4) -> list[Sample]:
    """driving_sample 0 ... n_train + n_test - 1 of source `source`: the first n_train in the train split."""
    return [dataclasses.replace(s, meta={**s.meta, "source": source})
            for s in (driving_sample(i, "train" if i < n_train else "test") for i in range(n_train + n_test))]


def write_shards(directory: Path, samples: list[Sample], per_shard: int = PER_SHARD,
                 config: dict | None = None) -> Path:
    """A prepared folder (shards and a manifest recording `config`) holding `samples`, each in its meta's split."""
    with shards.DatasetWriter(directory, per_shard) as writer:
        for s in samples:
            writer.write(shards.encode_sample(s))
        writer.finish({"data": "test"} if config is None else config, {})
    return directory


def render_settings(**changes) -> dict:
    """A manifest's config as prepare records it, with data.render for the small model's 16 x 32 images (and
    `changes` to it): what data_prep.compat checks a folder against."""
    render = dataclasses.replace(Config().data.render, height=IMAGE[0], width=IMAGE[1])
    return {"data": {"render": {**to_dict(render), **changes}}}


def save_planner_checkpoint(path: Path, planner: Planner, model: ModelConfig = SMALL_MODEL) -> Path:
    """A checkpoint of `planner` in the layout pipeline.model.checkpoint.load_planner reads (its config: the
    schema's defaults with this model and the planner's token grid, the goal pool cut to fit the grid)."""
    tok = planner.tokenizer
    tokens = TokenConfig(x_min=tok.x_min, x_max=tok.x_max, y_min=tok.y_min, y_max=tok.y_max, resolution=tok.resolution)
    decode = dataclasses.replace(Config().decode, top_k=min(Config().decode.top_k, tok.n_x * tok.n_y))
    cfg = dataclasses.replace(Config(), model=model, tokens=tokens, decode=decode)
    torch.save({"hyper_parameters": {"config": to_dict(cfg)},
                "state_dict": {f"model.{k}": v for k, v in planner.state_dict().items()}}, path)
    return path


def stage_inputs(tmp_path: Path, n_scenes: int) -> tuple[Path, Path]:
    """What a stage CLI test needs: a prepared folder of `n_scenes` road scenes (the first in train, the rest in
    test) and a checkpoint of small_planner(tokens=SCENE_TOKENS)."""
    scenes = [dataclasses.replace(s, meta={**s.meta, "split": "test" if i else "train"})
              for i, s in enumerate(road_scenes(n_scenes))]
    data = write_shards(tmp_path / "shards", scenes, per_shard=2, config=render_settings())
    return data, save_planner_checkpoint(tmp_path / "sft.ckpt", small_planner(tokens=SCENE_TOKENS))


def random_sample(rng: np.random.Generator, split: str = "train", index: int = 0, cameras: bool = True,
                  agents: int | None = None, source: str = "synthetic") -> Sample:
    """A Sample with every field filled with random values of the Sample schema's types and shapes."""
    a = int(rng.integers(0, 6)) if agents is None else agents
    states = rng.normal(size=(a, AGENT_FRAMES, 5)).astype(np.float32)
    valid = rng.random((a, AGENT_FRAMES)) > 0.3
    states[~valid] = np.nan  # invalid frames may hold anything, NaN included
    polygons = [MapPolygon(id=f"p{i}", type=POLYGON_TYPES[i % len(POLYGON_TYPES)],
                           exterior=rng.normal(size=(int(rng.integers(3, 9)), 2)).astype(np.float32) * 50)
                for i in range(int(rng.integers(0, 4)))]
    lanes = [Lane(id=f"l{i}", centerline=rng.normal(size=(int(rng.integers(2, 12)), 2)).astype(np.float32),
                  successors=[f"l{i + 1}"] if i % 2 == 0 else [], left=None if i % 3 else f"l{i + 7}",
                  right=f"l{i + 8}" if i % 2 else None, speed_limit=None if i % 2 else 13.4 + i)
             for i in range(int(rng.integers(0, 5)))]
    return Sample(
        ego_history=rng.normal(size=(4, 7)).astype(np.float32),
        command=int(rng.integers(0, 4)),
        instruction=f"keep lane, überhole {index}",  # non-ASCII text must survive too
        expert=rng.normal(size=(8, 3)).astype(np.float32),
        agents=Agents(tokens=[f"agent-{index}-{i}" for i in range(a)],
                      types=rng.integers(0, len(AGENT_TYPES), a).astype(np.int8),
                      size=rng.uniform(0.5, 12, (a, 3)).astype(np.float32), states=states, valid=valid),
        map=MapData(polygons=polygons, lanes=lanes, route_lane_ids=[lane.id for lane in lanes[:2]],
                    route=rng.normal(size=(int(rng.integers(0, 20)), 2)).astype(np.float32),
                    red_lights=[lane.id for lane in lanes[1:3]]),
        cameras=rng.integers(0, 256, (2, 3, 8, 16, 3), dtype=np.uint8) if cameras else None,
        meta={"source": source, "log": f"log{index // 3}", "ego_id": index, "t0": 0.1 * index + 1 / 3,
              "split": split, "location": "nowhere", "ego": {"length": 4.5, "width": 1.9, "height": 1.5,
                                                             "rear_axle_to_center": 1.3, "wheel_base": 2.7}},
    )


def assert_same(a, b, path: str = "sample") -> None:
    """Field-by-field equality: same types, arrays with the same dtype, shape and values (NaN = NaN)."""
    assert type(a) is type(b), f"{path}: {type(a).__name__} != {type(b).__name__}"
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert (a.dtype, a.shape) == (b.dtype, b.shape), f"{path}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"
        np.testing.assert_array_equal(a, b, err_msg=path)
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def flip_byte(path: Path, offset: int) -> None:
    """Corrupt one byte of a file in place."""
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x5A
    path.write_bytes(bytes(data))
