"""Nothing lost, nothing leaked: what a hostile but fair user did to the data path, and what it does now.

Shards are checked wherever they are read (size, sha256, sample count, each sample's split); a manifest names only
plain shard files; a failed or killed prepare leaves the previous dataset whole and no worker behind; the input
file list is part of what makes a dataset current; an empty split, a value float32 cannot hold and every skipped
file are reported, each user error of the stage in one line.

This module is itself a source ("faults"): each `*.json` file in data.root is a work unit, a dict with split, seed,
samples, and optional `bad` (sample indices reported as bad input), `huge` (sample indices built with a coordinate
of 1e39), `unreadable` (the file is bad input as a whole), `block_in` (a folder: the worker writes a file named
by its pid there, then sleeps).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from data_prep import shards, sources
from data_prep.builder import GlobalScene, Track, build_sample
from data_prep.inputs import input_fingerprint
from data_prep.stream import endless_samples, shard_urls, training_stream
from pipeline.config import load_config
from pipeline.errors import DataError
from pipeline.scene import Lane, MapData, MapPolygon
from stages import inputs as inputs_stage
from stages.prepare import main, prepare
from tests.factories import TRAIN_SAMPLES, flip_byte, random_sample, training_samples, write_shards

REPO = Path(__file__).resolve().parent.parent


# --- the "faults" source -----------------------------------------------------------------------------------------


def work_units(cfg):
    return sorted(str(p) for p in Path(cfg.data.root).glob("*.json"))


def unit_samples(unit, cfg, report):
    spec = json.loads(Path(unit).read_text())
    if "block_in" in spec:
        (Path(spec["block_in"]) / str(os.getpid())).touch()
        time.sleep(600)
    if spec.get("unreadable"):
        raise DataError(unit, "lanelet", "a closed lanelet", reason="truncated_xml")
    rng = np.random.default_rng(spec.get("seed", 0))
    for i in range(spec.get("samples", 0)):
        if i in spec.get("bad", ()):
            report.handle(DataError(unit, f"obstacle[{i}]/x", "a finite number", reason="nan_position"))
        elif i in spec.get("huge", ()):
            yield overflowing_sample(Path(unit).stem, spec["split"])
        else:
            sample = random_sample(rng, spec["split"], i, cameras=False)
            sample.meta["log"] = Path(unit).stem
            yield sample


@pytest.fixture(autouse=True)
def faults_source(monkeypatch):
    """This module as data.source=faults for each test, and gone after it (test_prepare lists the known sources)."""
    monkeypatch.setitem(sources._REGISTRY, "faults", __name__)


def overflowing_sample(log: str, split: str):
    """A Sample built by data_prep.builder from a scene where another car's x is 1e39 at one instant (finite in
    float64, beyond float32's range)."""
    def track(token, x0, huge_at=None):
        states = np.zeros((60, 7))
        states[:, 0], states[:, 3] = x0 + np.arange(60), 10.0
        if huge_at is not None:
            states[huge_at, 0] = 1e39
        return Track(token, "VEHICLE", 4.5, 1.8, 1.5, states, np.ones(60, bool))

    road = np.array([[-100, -2], [300, -2], [300, 2], [-100, 2], [-100, -2]], np.float64)
    lanes = [Lane("lane", np.array([[-100.0, 0.0], [300.0, 0.0]]))]
    scene = GlobalScene("faults", log, [track("ego", 0.0), track("car", 20.0, huge_at=30)],
                        MapData([MapPolygon("lane", "LANE", road)], lanes, np.zeros((0, 2)), []))
    with np.errstate(over="ignore"):  # the cast's overflow warning
        sample = build_sample(scene, 0, 15)
    sample.meta.update(split=split, file=log)
    return sample


def unit(root: Path, name: str, **spec) -> Path:
    root.mkdir(exist_ok=True)
    path = root / f"{name}.json"
    path.write_text(json.dumps(spec))
    return path


def good_inputs(root: Path) -> Path:
    unit(root, "u0", split="train", seed=1, samples=5)
    unit(root, "u1", split="test", seed=2, samples=3)
    return root


def settings(root: Path, out: Path, *overrides: str) -> list[str]:
    return ["data.source=faults", f"data.root={root}", f"data.out={out}", "data.samples_per_shard=2",
            "data.processes=1", *overrides]


def config(root: Path, out: Path, *overrides: str):
    return load_config(settings(root, out, *overrides), path=None)


def files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def one_line_error(capsys, code: int, args: list[str]) -> str:
    """Run the stage's CLI, which must exit with `code` and print its error as one line, no traceback."""
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.rstrip("\n").split("\n")[-1]  # tqdm's progress bar comes before it
    assert last.startswith("error: ")
    return last


# --- 1. shard integrity wherever shards are read -------------------------------------------------------------------


@pytest.fixture
def dataset(tmp_path) -> Path:
    """training_samples() written 4 per shard: train-000000 ... 000002, test-000000 and 000001."""
    return write_shards(tmp_path / "ds", training_samples())


def shard_keys(folder: Path, name: str) -> set[str]:
    with tarfile.open(folder / name) as tar:
        metas = [json.loads(tar.extractfile(m).read())["meta"] for m in tar.getmembers() if m.name.endswith(".json")]
    return {f"{m['source']}|{m['log']}|{m['ego_id']}|{float(m['t0']):.2f}" for m in metas}


def swap(a: Path, b: Path) -> None:
    tmp = a.with_suffix(".swap")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


def flip_in_last_sample(path: Path) -> None:
    """A byte inside the array values of the shard's last sample, which only a digest can see."""
    with tarfile.open(path) as tar:
        member = [m for m in tar.getmembers() if m.name.endswith(".expert.npy")][-1]
    flip_byte(path, member.offset_data + 130)


CORRUPTIONS = {
    "a test shard copied over a train shard": lambda d: shutil.copyfile(d / "test-000000.tar", d / "train-000001.tar"),
    "two train shards swapped": lambda d: swap(d / "train-000001.tar", d / "train-000002.tar"),
    "a byte flipped in a shard's last sample": lambda d: flip_in_last_sample(d / "train-000001.tar"),
}
READERS = {  # evaluation and RL's test scenes, validation, training and RL's endless stream
    "read_samples": lambda d: shards.read_samples(d, "train"),
    "training_stream": lambda d: training_stream(str(d), "train", shuffle=False),
    "endless_samples": lambda d: itertools.islice(endless_samples(str(d), "train", shuffle_buffer=1, seed=3),
                                                  3 * TRAIN_SAMPLES),
}


def read_until_error(samples) -> tuple[list[str], DataError]:
    got = []
    with pytest.raises(DataError) as e:
        for s in samples:
            got.append(s.key)
    return got, e.value


@pytest.mark.parametrize("reader", sorted(READERS))
@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_a_changed_local_shard_is_refused_by_its_size_or_hash_before_any_of_its_samples(dataset, corruption, reader):
    manifest = {s["name"]: s for s in shards.read_manifest(dataset)["shards"]}
    CORRUPTIONS[corruption](dataset)
    intact = {n for n in ("train-000000.tar", "train-000001.tar", "train-000002.tar")
              if hashlib.sha256((dataset / n).read_bytes()).hexdigest() == manifest[n]["sha256"]}
    got, err = read_until_error(READERS[reader](dataset))
    name = Path(err.file).name
    assert name not in intact and err.field in ("size", "sha256")
    recorded = manifest[name]["bytes"] if err.field == "size" else manifest[name]["sha256"]
    assert f"expected {recorded} " in str(err) and "as manifest.json records" in str(err)
    assert set(got) <= set().union(*(shard_keys(dataset, n) for n in intact))  # nothing of a changed shard


@pytest.mark.parametrize("reader", sorted(READERS))
def test_a_sample_of_the_other_split_is_refused_naming_shard_and_sample(dataset, reader):
    """The test shard copied over a train shard with the manifest rewritten to match it: its size and hash agree,
    its samples' split does not."""
    shutil.copyfile(dataset / "test-000000.tar", dataset / "train-000001.tar")
    doc = json.loads((dataset / "manifest.json").read_text())
    entry = next(s for s in doc["shards"] if s["name"] == "train-000001.tar")
    data = (dataset / "train-000001.tar").read_bytes()
    entry.update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest())
    (dataset / "manifest.json").write_text(json.dumps(doc))
    got, err = read_until_error(READERS[reader](dataset))
    assert err.file == str(dataset / "train-000001.tar") and err.field.endswith(".meta.json split")
    assert err.field.split(".")[0] in {"00000000", "00000001", "00000002", "00000003"}  # a test sample's key
    assert "'train', the split of its shard, got 'test'" in str(err)
    assert not set(got) & shard_keys(dataset, "train-000001.tar")


def test_a_shard_streamed_from_a_url_is_hashed_as_it_streams_and_refused_at_its_end(dataset):
    """Two train shards swapped: each sample's digest and the sample counts hold, the shard hash does not. From a URL
    the shard's samples are read before its hash is known, so the error comes after them."""
    swap(dataset / "train-000001.tar", dataset / "train-000002.tar")
    got, err = read_until_error(training_stream(f"file://{dataset}", "train", shuffle=False))
    assert err.file == f"file://{dataset}/train-000001.tar" and err.field in ("size", "sha256")
    assert got == [s.key for s in training_samples()[:4] + training_samples()[8:12]]


def test_each_local_shard_is_hashed_once_per_process_until_its_file_changes(dataset, monkeypatch):
    hashed = []
    real = shards._sha256
    monkeypatch.setattr(shards, "_sha256", lambda f: hashed.append(Path(f.name).name) or real(f))
    monkeypatch.setattr(shards, "_VERIFIED", {})
    stream = training_stream(str(dataset), "train", shuffle_buffer=2)
    for _ in range(2):  # two epochs
        assert len(list(stream)) == TRAIN_SAMPLES
    assert sorted(hashed) == ["train-000000.tar", "train-000001.tar", "train-000002.tar"]
    copy = dataset / "copy.tmp"
    shutil.copyfile(dataset / "train-000001.tar", copy)
    os.replace(copy, dataset / "train-000001.tar")  # the same bytes in another file
    assert len(list(stream)) == TRAIN_SAMPLES
    assert hashed[3:] == ["train-000001.tar"]


# --- 2. a manifest names plain shard files only ----------------------------------------------------------------


@pytest.mark.parametrize("name", ["pipe:touch owned; cat train-000000.tar", "../elsewhere/train-000000.tar",
                                  "http://example.com/train-000000.tar", "/tmp/train-000000.tar", "train-00000١.tar"])
def test_a_manifest_shard_name_that_is_not_a_plain_shard_file_is_refused_and_never_opened(dataset, monkeypatch, name):
    monkeypatch.chdir(dataset)  # data.out=., as the user had it: a pipe: name would reach gopen as it stands
    doc = json.loads(Path("manifest.json").read_text())
    doc["shards"][1]["name"] = name
    Path("manifest.json").write_text(json.dumps(doc))
    for read in (lambda: list(shards.read_samples(".", "train")), lambda: list(training_stream(".", "train")),
                 lambda: shard_urls(".", "train"), lambda: shards.read_manifest(".")):
        with pytest.raises(DataError) as e:
            read()
        assert (e.value.file, e.value.field) == ("manifest.json", "shards[1].name")
        assert "a plain shard file name, train-NNNNNN.tar or test-NNNNNN.tar" in str(e.value)
    assert not shards.is_current(".", {"data": "test"})
    assert not Path("owned").exists()


# --- 3. a failed prepare leaves the previous dataset whole -------------------------------------------------------


def test_a_failed_prepare_leaves_the_previous_dataset_untouched(tmp_path, capsys):
    root, out = good_inputs(tmp_path / "inputs"), tmp_path / "out"
    prepare(config(root, out))
    before = files(out)
    unit(root, "u2", unreadable=True)
    line = one_line_error(capsys, 2, settings(root, out, "data.on_error=raise"))
    assert line == f"error: {root / 'u2.json'}: field 'lanelet': expected a closed lanelet"
    assert files(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inputs", "out"]  # no staging folder left


def test_prepare_refuses_to_replace_a_folder_it_did_not_write(tmp_path, capsys):
    root, out = good_inputs(tmp_path / "inputs"), tmp_path / "notes"
    out.mkdir()
    (out / "README").write_text("mine")
    line = one_line_error(capsys, 2, settings(root, out))
    assert line.startswith("error: data.out: expected an empty folder or one that prepare wrote") and "README" in line
    assert files(out) == {"README": b"mine"}


# --- 4. pool workers die with a killed prepare -------------------------------------------------------------------


def _stat(pid: int) -> list[str] | None:
    """/proc/<pid>/stat after the command name (state, ppid, ...), None when the process is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return None


def _children(pid: int) -> set[int]:
    return {int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()
            and (st := _stat(int(p.name))) is not None and int(st[1]) == pid}


def _alive(pid: int) -> bool:
    st = _stat(pid)
    return st is not None and st[0] not in ("Z", "X")  # a zombie is dead, waiting for init to reap it


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG and /proc are Linux's")
def test_killing_prepare_kills_its_workers_and_leaves_the_previous_dataset_whole(tmp_path):
    root, out, started = good_inputs(tmp_path / "inputs"), tmp_path / "out", tmp_path / "started"
    prepare(config(root, out))
    before = files(out)
    started.mkdir()
    for name in ("b0", "b1"):
        unit(root, name, split="train", block_in=str(started))
    script = (f"import tests.test_faults_data as t; from pathlib import Path; t.sources.register('faults', t); "
              f"t.prepare(t.config(Path({str(root)!r}), Path({str(out)!r}), 'data.processes=2'))")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while len(list(started.iterdir())) < 2:
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the workers did not start"
            time.sleep(0.1)
        workers = {int(p.name) for p in started.iterdir()}
        assert workers <= _children(proc.pid)
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 5
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    survivors = [w for w in workers if _alive(w)]
    for w in survivors:  # not left sleeping if this fails
        os.kill(w, signal.SIGKILL)
    assert not survivors
    assert files(out) == before
    (leftover,) = [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")]
    assert leftover == f".out.staging-{proc.pid}"
    for name in ("b0", "b1"):
        (root / name).with_suffix(".json").unlink()
    prepare(config(root, out))  # the next run, up to date, still clears the leftover
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inputs", "out", "started"] and files(out) == before


# --- 5. the input files are part of what makes a dataset current -------------------------------------------------


def test_adding_or_removing_an_input_file_reruns_prepare(tmp_path, capsys):
    root, out = good_inputs(tmp_path / "inputs"), tmp_path / "out"
    first = prepare(config(root, out))
    assert first["config"]["inputs"] == {"root": input_fingerprint(config(root, out).data)["root"]}
    assert first["config"]["inputs"]["root"]["files"] == 2
    assert prepare(config(root, out)) == first and "up to date" in capsys.readouterr().err
    unit(root, "u2", split="train", seed=3, samples=3)
    grown = prepare(config(root, out))
    assert "up to date" not in capsys.readouterr().err
    assert grown["splits"]["train"]["samples"] == first["splits"]["train"]["samples"] + 3
    (root / "u2.json").unlink()
    again = prepare(config(root, out))
    assert "up to date" not in capsys.readouterr().err
    assert again["content_hash"] == first["content_hash"] and again["config"] == first["config"]


def test_dvc_reruns_prepare_when_the_inputs_stage_sees_other_files(tmp_path, monkeypatch):
    """The `inputs` stage runs on every repro and writes data.root's fingerprint; prepare depends on that file."""
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    assert stages["inputs"]["always_changed"] is True
    assert stages["inputs"]["outs"] == [{inputs_stage.OUT: {"cache": False}}]
    assert inputs_stage.OUT in stages["prepare"]["deps"]
    root = good_inputs(tmp_path / "inputs")
    monkeypatch.chdir(tmp_path)

    def stage_output() -> dict:
        inputs_stage.main([f"data.root={root}"])
        return json.loads(Path(inputs_stage.OUT).read_text())

    first = stage_output()
    assert first["root"] == input_fingerprint(load_config([f"data.root={root}"], path=None).data)["root"]
    assert stage_output() == first
    (root / "u1.json").unlink()
    assert stage_output()["root"]["files"] == 1
    unit(root, "u1", split="test", seed=2, samples=3)
    unit(root, "u2", split="train", seed=3, samples=1)
    assert stage_output()["root"]["files"] == 3
    assert load_config([], path=None).data.root == ""
    inputs_stage.main([])  # highway-env reads no folder: an empty fingerprint, which never changes
    assert json.loads(Path(inputs_stage.OUT).read_text()) == {}


# --- 6. an empty split is an error ---------------------------------------------------------------------------------


@pytest.mark.parametrize("split", ["train", "test"])
def test_inputs_that_give_an_empty_split_are_an_error_naming_the_split_and_the_root(tmp_path, capsys, split):
    root, out = tmp_path / "inputs", tmp_path / "out"
    other = "test" if split == "train" else "train"
    unit(root, "u0", split=other, samples=2)
    unit(root, "u1", split=split, samples=3, bad=[0, 1, 2])
    with pytest.raises(DataError) as e:
        prepare(config(root, out))
    assert (e.value.file, e.value.field) == (str(root), f"splits.{split}")
    assert f"at least one {split} sample from data.source=faults, got none" in str(e.value)
    assert "skipped: 3 nan_position" in str(e.value)
    assert one_line_error(capsys, 2, settings(root, out)) == f"error: {e.value}"
    assert not out.exists()


# --- 7. every skipped file and sample is listed ------------------------------------------------------------------


def test_skip_lists_every_dropped_file_and_sample_with_its_reason(tmp_path):
    root = tmp_path / "inputs"
    unit(root, "u0", split="train", samples=4, bad=[1, 2])
    unit(root, "u1", unreadable=True)
    unit(root, "u2", unreadable=True)
    unit(root, "u3", split="test", samples=2, bad=[0])
    manifest = prepare(config(root, tmp_path / "out", "data.processes=2"))
    path = {name: root / f"{name}.json" for name in ("u0", "u1", "u2", "u3")}
    assert manifest["skipped"] == {
        "counts": {"nan_position": 3, "truncated_xml": 2},
        "entries": [
            {"reason": "nan_position", "message": f"{path['u0']}: field 'obstacle[1]/x': expected a finite number"},
            {"reason": "nan_position", "message": f"{path['u0']}: field 'obstacle[2]/x': expected a finite number"},
            {"reason": "truncated_xml", "message": f"{path['u1']}: field 'lanelet': expected a closed lanelet"},
            {"reason": "truncated_xml", "message": f"{path['u2']}: field 'lanelet': expected a closed lanelet"},
            {"reason": "nan_position", "message": f"{path['u3']}: field 'obstacle[0]/x': expected a finite number"},
        ]}
    assert manifest["splits"]["train"]["samples"] == 2 and manifest["splits"]["test"]["samples"] == 1


# --- 8. float32 overflow is bad input ------------------------------------------------------------------------------


def test_a_coordinate_beyond_float32_is_bad_input_counted_or_raised_never_dropped(tmp_path):
    sample = overflowing_sample("u0", "train")  # what the source below yields for sample 1 of u0
    assert sample.agents.tokens == ["car"]  # the builder keeps the car, its x now infinite in float32
    with pytest.raises(DataError) as e:
        shards.encode_sample(sample)
    assert (e.value.file, e.value.field) == ("sample faults|u0|ego|1.5 (file u0)", "agents[car].states")
    assert "finite values within float32's range" in str(e.value)

    root = tmp_path / "inputs"
    unit(root, "u0", split="train", seed=1, samples=3, huge=[1])
    unit(root, "u1", split="test", seed=2, samples=2)
    manifest = prepare(config(root, tmp_path / "out"))
    assert manifest["skipped"] == {"counts": {"non_finite_value": 1},
                                   "entries": [{"reason": "non_finite_value", "message": str(e.value)}]}
    assert manifest["splits"]["train"]["samples"] == 2  # the unit's other samples are kept
    with pytest.raises(DataError, match=r"field 'agents\[car\]\.states'"):
        prepare(config(root, tmp_path / "raised", "data.on_error=raise"))
    assert not (tmp_path / "raised").exists()
