"""Shard encoding, writing and reading: exact round trips, the manifest, truncated and corrupt shards, the stream."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from data_prep import shards
from data_prep.stream import shard_urls, training_stream
from pipeline.errors import DataError
from pipeline.scene import Lane, Sample
from tests.factories import assert_same, flip_byte, random_sample


def write_dataset(directory: Path, samples: list[Sample], per_shard: int = 3) -> dict:
    with shards.DatasetWriter(directory, per_shard) as writer:
        for s in samples:
            writer.write(shards.encode_sample(s))
        return writer.finish({"data": {"made_by": "test"}}, {"counts": {}, "entries": []})


@pytest.fixture
def dataset(tmp_path):
    rng = np.random.default_rng(7)
    samples = [random_sample(rng, "train", i, cameras=i % 4 != 1, agents=0 if i == 2 else None) for i in range(8)]
    samples += [random_sample(rng, "test", 100 + i, source="other") for i in range(2)]
    manifest = write_dataset(tmp_path / "ds", samples)
    return tmp_path / "ds", samples, manifest


def test_encode_decode_in_memory_is_exact():
    rng = np.random.default_rng(0)
    for i in range(20):
        s = random_sample(rng, index=i, cameras=bool(i % 2))
        if i == 3:  # any number of frames and cameras (data.render.camera_yaws_deg sets the cameras)
            s.cameras = rng.integers(0, 256, (2, 5, 4, 6, 3), dtype=np.uint8)
        record = {"__key__": "k", **shards.encode_sample(s).members}
        assert_same(shards.decode_sample(record), s)


def test_written_folder_reads_back_equal_in_order(dataset):
    directory, samples, _ = dataset
    for split in ("train", "test"):
        expected = [s for s in samples if s.meta["split"] == split]
        got = list(shards.read_samples(directory, split))
        assert len(got) == len(expected)
        for g, e in zip(got, expected):
            assert_same(g, e)


def test_manifest_counts_shards_and_content_hash(dataset):
    directory, _, manifest = dataset
    assert manifest == json.loads((directory / "manifest.json").read_text())
    assert manifest["splits"]["train"] == {"samples": 8, "shards": 3, "sources": {"synthetic": 8}}
    assert manifest["splits"]["test"] == {"samples": 2, "shards": 1, "sources": {"other": 2}}
    assert manifest["sources"] == {"other": {"train": 0, "test": 2}, "synthetic": {"train": 8, "test": 0}}
    names = ["test-000000.tar", "train-000000.tar", "train-000001.tar", "train-000002.tar"]
    assert [s["name"] for s in manifest["shards"]] == names
    assert [s["samples"] for s in manifest["shards"]] == [2, 3, 3, 2]
    assert sorted(p.name for p in directory.iterdir()) == sorted(names + ["manifest.json"])
    assert (directory / "manifest.json").stat().st_mode == (directory / names[0]).stat().st_mode
    whole = hashlib.sha256(b"".join((directory / n).read_bytes() for n in names)).hexdigest()
    assert manifest["content_hash"] == whole
    for s in manifest["shards"]:
        data = (directory / s["name"]).read_bytes()
        assert s["bytes"] == len(data) and s["sha256"] == hashlib.sha256(data).hexdigest()


def test_same_samples_give_identical_shards(tmp_path):
    rng = np.random.default_rng(3)
    samples = [random_sample(rng, index=i) for i in range(4)]
    first, second = write_dataset(tmp_path / "a", samples), write_dataset(tmp_path / "b", samples)
    assert first["content_hash"] == second["content_hash"]


def test_shards_read_without_this_code(dataset):
    """Plain tarfile + numpy (no pickle) + json + PIL are enough to read a shard."""
    directory, samples, _ = dataset
    with tarfile.open(directory / "train-000000.tar") as tar:
        members = {m.name: tar.extractfile(m).read() for m in tar.getmembers()}
    key = "00000000"
    np.testing.assert_array_equal(np.load(io.BytesIO(members[f"{key}.ego_history.npy"]), allow_pickle=False),
                                  samples[0].ego_history)
    doc = json.loads(members[f"{key}.meta.json"])
    assert doc["meta"] == samples[0].meta and doc["instruction"] == samples[0].instruction
    assert [p["id"] for p in doc["polygons"]] == [p.id for p in samples[0].map.polygons]
    front_now = np.asarray(Image.open(io.BytesIO(members[f"{key}.cam1_1.png"])))
    np.testing.assert_array_equal(front_now, samples[0].cameras[1, 1])


def test_encode_rejects_samples_off_the_schema():
    rng = np.random.default_rng(1)
    s = random_sample(rng)
    s.ego_history = s.ego_history.astype(np.float64)
    with pytest.raises(ValueError, match=r"ego_history\.npy: expected float32 of shape \(4, 7\), got float64"):
        shards.encode_sample(s)
    s = random_sample(rng, agents=3)
    s.agents.tokens = s.agents.tokens[:2]
    with pytest.raises(ValueError, match="agents: 2 tokens"):
        shards.encode_sample(s)
    s = random_sample(rng)
    s.meta["split"] = "val"
    with pytest.raises(ValueError, match=r"meta\['split'\]: expected one of"):
        shards.encode_sample(s)
    s = random_sample(rng)
    s.map.lanes = [Lane(id="L7", centerline=np.zeros((3, 2)))]
    with pytest.raises(ValueError, match=r"lane L7\.centerline: expected float32 \(P, 2\), got float64"):
        shards.encode_sample(s)
    s = random_sample(rng)
    s.meta["extra"] = {1, 2}
    with pytest.raises(ValueError, match="meta.json: .*set"):
        shards.encode_sample(s)


def _tar_offsets(path: Path) -> list[tuple[int, int, str]]:
    """(header offset, data offset, name) of every member."""
    with tarfile.open(path) as tar:
        return [(m.offset, m.offset_data, m.name) for m in tar.getmembers()]


@pytest.mark.parametrize("where", ["mid_member", "member_boundary", "sample_boundary", "mid_header"])
def test_truncated_shard_is_refused_naming_it(dataset, where):
    directory, _, manifest = dataset
    path = directory / "train-000001.tar"
    offsets = _tar_offsets(path)
    first_of_second = next(i for i, (_, _, name) in enumerate(offsets) if name.startswith("00000004."))
    cut = {"mid_member": offsets[3][1] + 10, "member_boundary": offsets[3][0],
           "sample_boundary": offsets[first_of_second][0], "mid_header": offsets[5][0] + 100}[where]
    path.write_bytes(path.read_bytes()[:cut])
    with pytest.raises(DataError, match="train-000001.tar") as e:
        list(shards.read_samples(directory, "train"))
    assert e.value.field == "size"
    # Streamed from a URL, where the size is known only at the end, the per-shard checks refuse it as it reads.
    with pytest.raises(DataError, match="train-000001.tar"):
        list(training_stream(f"file://{directory}", "train", shuffle=False))


def test_corrupt_member_is_refused_naming_shard_and_sample(dataset):
    """Locally the shard's hash refuses it before any sample; streamed from a URL, the sample's own digest does."""
    directory, _, _ = dataset
    path = directory / "train-000000.tar"
    header, data, name = next(o for o in _tar_offsets(path) if o[2] == "00000001.expert.npy")
    flip_byte(path, data + 130)  # inside the array values: only a digest can tell
    with pytest.raises(DataError, match=r"train-000000\.tar: field 'sha256'"):
        list(shards.read_samples(directory, "train"))
    with pytest.raises(DataError, match=r"train-000000\.tar: field '00000001\.sha256'"):
        list(training_stream(f"file://{directory}", "train", shuffle=False))


@pytest.mark.parametrize("member, field", [(0, "'samples'"), (5, r"'00000001\.sha256'")])
def test_corrupt_tar_header_is_refused_naming_shard(dataset, member, field):
    """The header of the second sample's first member (the archive seems to end between samples) or of a
    later one (the sample seems cut short), as a URL stream meets it (locally the shard's hash refuses it first)."""
    directory, _, _ = dataset
    path = directory / "train-000000.tar"
    header, _, _ = [o for o in _tar_offsets(path) if o[2].startswith("00000001.")][member]
    flip_byte(path, header + 3)  # a name byte: the header checksum fails and tarfile ends the archive there
    with pytest.raises(DataError, match=rf"train-000000\.tar: field {field}"):
        list(training_stream(f"file://{directory}", "train", shuffle=False))
    with pytest.raises(DataError, match=r"train-000000\.tar: field 'sha256'"):
        list(shards.read_samples(directory, "train"))


def test_bad_member_content_names_the_member():
    rng = np.random.default_rng(2)
    members = shards.encode_sample(random_sample(rng)).members
    members["route.npy"] = b"not an npy file"
    members[shards.DIGEST_MEMBER] = shards._digest(members).encode()  # a consistent but malformed sample
    with pytest.raises(DataError, match=r"s\.tar: field 'k\.route\.npy': expected a \.npy array"):
        shards.decode_sample({"__key__": "k", **members}, "s.tar")
    members = shards.encode_sample(random_sample(rng)).members
    members["expert.npy"] = shards._npy(np.zeros((8, 2), np.float32))
    members[shards.DIGEST_MEMBER] = shards._digest(members).encode()
    with pytest.raises(DataError, match=r"'k\.expert\.npy': expected expert\.npy: expected float32 of shape \(8, 3\)"):
        shards.decode_sample({"__key__": "k", **members}, "s.tar")


def test_folder_without_manifest_is_refused(dataset):
    directory, _, _ = dataset
    (directory / "manifest.json").unlink()
    with pytest.raises(DataError, match="manifest.json"):
        list(shards.read_samples(directory, "train"))
    with pytest.raises(DataError, match="manifest.json"):
        training_stream(str(directory), "train")


def _keys(samples) -> list[str]:
    return [s.key for s in samples]


def test_stream_shuffles_reproducibly_and_yields_each_sample_once(dataset):
    directory, samples, _ = dataset
    train_keys = _keys(s for s in samples if s.meta["split"] == "train")
    first = _keys(training_stream(str(directory), "train", shuffle_buffer=4, seed=1))
    assert sorted(first) == sorted(train_keys) and first != train_keys
    assert _keys(training_stream(str(directory), "train", shuffle_buffer=4, seed=1)) == first
    ds = training_stream(str(directory), "train", shuffle_buffer=4, seed=1)
    epochs = [_keys(ds), _keys(ds)]
    assert epochs[0] == first and epochs[1] != first and sorted(epochs[1]) == sorted(train_keys)
    assert _keys(training_stream(str(directory), "train", shuffle=False)) == train_keys


def test_stream_splits_shards_by_node(dataset, monkeypatch):
    directory, samples, manifest = dataset
    per_rank = []
    for rank in range(2):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        per_rank.append(_keys(training_stream(str(directory), "train", shuffle_buffer=2, seed=5)))
    assert per_rank[0] and per_rank[1] and not set(per_rank[0]) & set(per_rank[1])
    assert sorted(per_rank[0] + per_rank[1]) == sorted(_keys(s for s in samples if s.meta["split"] == "train"))


def test_stream_splits_shards_by_dataloader_worker(dataset):
    import torch.utils.data

    directory, samples, _ = dataset
    loader = torch.utils.data.DataLoader(training_stream(str(directory), "train", shuffle_buffer=2),
                                         batch_size=None, num_workers=2, collate_fn=lambda s: s)
    assert sorted(_keys(loader)) == sorted(_keys(s for s in samples if s.meta["split"] == "train"))


def test_stream_from_config_shuffles_train_only(dataset):
    from data_prep.stream import stream_from_config
    from pipeline.config import load_config

    directory, samples, _ = dataset
    cfg = load_config([f"data.out={directory}", "train.shuffle_buffer=4", "train.seed=1"], path=None)
    assert _keys(stream_from_config(cfg, "train")) == _keys(training_stream(str(directory), shuffle_buffer=4, seed=1))
    assert _keys(stream_from_config(cfg, "test")) == _keys(s for s in samples if s.meta["split"] == "test")


def test_stream_reads_a_url_location(dataset):
    """A URL prefix (here file://) goes through webdataset's gopen for the manifest and the shards alike."""
    directory, samples, _ = dataset
    got = list(training_stream(f"file://{directory}", "train", shuffle=False))
    want = [s for s in samples if s.meta["split"] == "train"]
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert_same(g, w)
    assert shard_urls(f"file://{directory}/", "test")[0] == [f"file://{directory}/test-000000.tar"]
