"""Stage `prepare` end to end on a synthetic source: what is written, skip/raise, re-runs, interruptions.

This module is itself the synthetic source (registered as "synthetic"): `UNITS` describes the work units,
each a dict with name, split, seed, samples, and optional `bad` (sample indices reported as bad input),
`escape` (a DataError that escapes the source), `fail_at` / `kill_at` (sample index at which the source raises
RuntimeError / SIGKILLs its own process).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tarfile
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import pytest

from data_prep import shards, sources
from data_prep.skips import SkipReport
from data_prep.stream import endless_samples, training_stream
from pipeline.config import load_config, to_dict
from pipeline.errors import ConfigError, DataError
from stages.prepare import main, prepare
from tests.factories import assert_same, flip_byte, random_sample

REPO = Path(__file__).resolve().parent.parent
UNITS: list[dict] = []
CALLS = {"work_units": 0}


def work_units(cfg):
    CALLS["work_units"] += 1
    return [dict(u) for u in UNITS]


def unit_samples(unit, cfg, report):
    rng = np.random.default_rng(unit["seed"])
    if unit.get("escape"):
        yield _sample(rng, unit, 0)
        raise DataError(f"{unit['name']}.xml", "lanelet", "a closed lanelet", reason="truncated_xml")
    for i in range(unit["samples"]):
        if i == unit.get("fail_at"):
            raise RuntimeError("interrupted")
        if i == unit.get("kill_at"):
            os.kill(os.getpid(), signal.SIGKILL)
        sample = _sample(rng, unit, i)
        if i in unit.get("bad", ()):
            report.handle(DataError(f"{unit['name']}.xml", "x", "a finite number", reason="nan_position"))
            continue
        yield sample


def _sample(rng, unit, i):
    s = random_sample(rng, unit["split"], i, cameras=i % 2 == 0)
    s.meta["log"] = unit["name"]
    return s


sources.register("synthetic", sys.modules[__name__])


def expected_samples(units, split):
    out = []
    for u in units:
        if not u.get("escape"):
            out += [s for s in unit_samples(u, None, SkipReport("skip")) if s.meta["split"] == split]
    return out


def make_units(*specs):
    return [{"name": f"u{i}", "seed": 100 + i, **spec} for i, spec in enumerate(specs)]


@pytest.fixture
def units(monkeypatch):
    def set_units(*specs):
        monkeypatch.setattr(sys.modules[__name__], "UNITS", make_units(*specs))
        return UNITS

    return set_units


def config(out: Path, *overrides: str):
    return load_config(["data.source=synthetic", f"data.out={out}", "data.samples_per_shard=4", "data.processes=1",
                        *overrides], path=None)


def keys(samples) -> list[str]:
    return [s.key for s in samples]


def shard_files(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name != "manifest.json")


def test_prepare_writes_what_the_source_made(tmp_path, units):
    us = units({"split": "train", "samples": 5}, {"split": "test", "samples": 2}, {"split": "train", "samples": 0},
               {"split": "train", "samples": 6})
    cfg = config(tmp_path / "out")
    manifest = prepare(cfg)
    assert manifest["splits"]["train"] == {"samples": 11, "shards": 3, "sources": {"synthetic": 11}}
    assert manifest["splits"]["test"] == {"samples": 2, "shards": 1, "sources": {"synthetic": 2}}
    assert manifest["sources"] == {"synthetic": {"train": 11, "test": 2}}
    data = to_dict(cfg)["data"]
    assert manifest["config"] == {"data": {k: v for k, v in data.items() if k not in ("out", "processes")},
                                  "inputs": {}}  # the source reads no data.root
    assert manifest["skipped"] == {"counts": {}, "entries": []}
    assert shard_files(tmp_path / "out") == ["test-000000.tar", "train-000000.tar", "train-000001.tar",
                                             "train-000002.tar"]
    for split in ("train", "test"):
        got, want = list(shards.read_samples(tmp_path / "out", split)), expected_samples(us, split)
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert_same(g, w)


def test_split_test_puts_every_sample_in_the_test_split_and_a_stream_of_its_train_split_says_why_it_is_empty(
        tmp_path, units):
    us = units({"split": "train", "samples": 5}, {"split": "test", "samples": 2}, {"split": "train", "samples": 3})
    out = tmp_path / "out"
    manifest = prepare(config(out, "data.split=test"))
    assert manifest["splits"]["train"]["samples"] == 0 and manifest["splits"]["test"]["samples"] == 10
    assert manifest["config"]["data"]["split"] == "test" and shard_files(out)[0] == "test-000000.tar"
    got = list(shards.read_samples(out, "test"))
    made = [s for u in us for s in unit_samples(u, None, SkipReport("skip"))]  # both of the source's splits, in order
    assert keys(got) == keys(made) and {s.meta["split"] for s in got} == {"test"}
    for g, w in zip(got, made):
        w.meta["split"] = "test"
        assert_same(g, w)
    for stream in (lambda: training_stream(str(out)), lambda: next(endless_samples(str(out)))):
        with pytest.raises(DataError) as e:
            stream()
        assert (e.value.file, e.value.field) == (str(out / "manifest.json"), "shards")
        assert "at least one train shard, got none: it was prepared with data.split=test" in str(e.value)


def test_split_test_still_needs_test_samples(tmp_path, units):
    units({"split": "train", "samples": 2, "bad": [0, 1]})
    with pytest.raises(DataError, match="at least one test sample from data.source=synthetic, got none"):
        prepare(config(tmp_path / "out", "data.split=test"))


def test_parallel_prepare_writes_the_same_bytes_as_serial(tmp_path, units):
    units(*({"split": "train" if i % 3 else "test", "samples": 1 + i % 4} for i in range(7)))
    serial = prepare(config(tmp_path / "serial"))
    parallel = prepare(config(tmp_path / "parallel", "data.processes=2"))
    assert parallel["content_hash"] == serial["content_hash"]
    assert parallel["shards"] == serial["shards"]
    for name in shard_files(tmp_path / "serial") + ["manifest.json"]:  # the manifest too: no path, no process count
        assert (tmp_path / "parallel" / name).read_bytes() == (tmp_path / "serial" / name).read_bytes(), name


@pytest.mark.parametrize("processes", [1, 2])
def test_skip_drops_and_counts_by_reason(tmp_path, units, processes):
    us = units({"split": "train", "samples": 5, "bad": [1, 3]}, {"split": "train", "escape": True, "samples": 0},
               {"split": "test", "samples": 3, "bad": [0]})
    manifest = prepare(config(tmp_path / "out", f"data.processes={processes}"))
    assert manifest["skipped"]["counts"] == {"nan_position": 3, "truncated_xml": 1}
    assert [e["message"] for e in manifest["skipped"]["entries"] if e["reason"] == "truncated_xml"] == [
        "u1.xml: field 'lanelet': expected a closed lanelet"]
    assert manifest["splits"]["train"]["samples"] == 3 and manifest["splits"]["test"]["samples"] == 2
    assert keys(shards.read_samples(tmp_path / "out", "train")) == keys(expected_samples(us, "train"))


@pytest.mark.parametrize("processes", [1, 2])
@pytest.mark.parametrize("spec", [{"samples": 5, "bad": [2]}, {"samples": 1, "escape": True}])
def test_raise_stops_at_the_first_error(tmp_path, units, processes, spec):
    units({"split": "train", "samples": 5}, {"split": "train", **spec}, {"split": "test", "samples": 2})
    with pytest.raises(DataError, match=r"u1\.xml: field"):
        prepare(config(tmp_path / "out", "data.on_error=raise", f"data.processes={processes}"))
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_rerun_is_a_noop_unless_config_changes_or_forced(tmp_path, units):
    units({"split": "train", "samples": 9}, {"split": "test", "samples": 3})
    out = tmp_path / "out"
    first = prepare(config(out, "data.samples_per_shard=2"))
    assert len(first["shards"]) == 7
    stamps = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    calls = CALLS["work_units"]
    assert prepare(config(out, "data.samples_per_shard=2")) == first
    assert CALLS["work_units"] == calls and {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == stamps

    prepare(config(out, "data.samples_per_shard=2"), force=True)
    assert CALLS["work_units"] == calls + 1

    flip_byte(out / "train-000001.tar", 700)  # edited shards no longer match the manifest's hash: rewrite
    assert prepare(config(out, "data.samples_per_shard=2"))["content_hash"] == first["content_hash"]
    assert CALLS["work_units"] == calls + 2

    changed = prepare(config(out))  # 4 per shard: fewer shards, and none of the old ones may linger
    assert [s["name"] for s in changed["shards"]] == shard_files(out) == ["test-000000.tar", "train-000000.tar",
                                                                        "train-000001.tar", "train-000002.tar"]


def test_max_files_limits_the_work_units(tmp_path, units):
    us = units({"split": "train", "samples": 2}, {"split": "test", "samples": 3}, {"split": "train", "samples": 4})
    manifest = prepare(config(tmp_path / "out", "data.max_files=2"))
    assert manifest["splits"]["train"]["samples"] == 2 and manifest["splits"]["test"]["samples"] == 3
    assert keys(shards.read_samples(tmp_path / "out", "train")) == keys(expected_samples(us[:2], "train"))


def test_unknown_source_names_the_known_ones(tmp_path, capsys):
    known = "commonroad, highway_env, navsim, scenarionet, synthetic"
    with pytest.raises(ConfigError, match=f"unknown source 'nope'; known sources: {known}"):
        sources.get_source("nope")
    with pytest.raises(SystemExit) as e:
        main(["data.source=nope", f"data.out={tmp_path / 'out'}"])
    assert e.value.code == 2 and "data.source: unknown source 'nope'" in capsys.readouterr().err


def test_bad_settings_are_config_errors(tmp_path, units):
    units({"split": "train", "samples": 1})
    with pytest.raises(ConfigError, match=r"data.on_error'?: Invalid value 'ignore', expected one of \[skip, raise\]"):
        prepare(config(tmp_path / "out", "data.on_error=ignore"))
    with pytest.raises(ConfigError, match=r"data.split'?: Invalid value 'train', expected one of \[source, test\]"):
        prepare(config(tmp_path / "out", "data.split=train"))
    with pytest.raises(ConfigError, match="data.processes: expected 0 .* got -2"):
        prepare(config(tmp_path / "out", "data.processes=-2"))
    units()
    with pytest.raises(ConfigError, match="data.source=synthetic: no work units"):
        prepare(config(tmp_path / "out"))


def assert_unfinished(folder: Path, per_shard: int = 4) -> None:
    """No manifest, and every file named like a shard is a whole tar of `per_shard` samples."""
    assert not (folder / "manifest.json").exists()
    for name in shard_files(folder):
        if not name.startswith("."):
            with tarfile.open(folder / name) as tar:
                assert len({m.name.split(".")[0] for m in tar.getmembers()}) == per_shard, name
    with pytest.raises(DataError, match="manifest.json"):
        list(shards.read_samples(folder, "train"))


def test_failed_prepare_leaves_no_output_and_no_staging_folder(tmp_path, units):
    units({"split": "train", "samples": 6}, {"split": "train", "samples": 3},
          {"split": "train", "samples": 3, "fail_at": 2})
    with pytest.raises(RuntimeError, match="interrupted"):
        prepare(config(tmp_path / "out"))
    assert list(tmp_path.iterdir()) == []


def test_killed_prepare_leaves_whole_shards_in_its_staging_folder_which_the_next_run_removes(tmp_path, units):
    specs = [{"split": "train", "samples": 6}, {"split": "test", "samples": 1},
             {"split": "train", "samples": 3, "kill_at": 1}]
    out = tmp_path / "out"
    script = ("import tests.test_prepare as t; "
              f"t.UNITS[:] = t.make_units(*{specs!r}); "
              f"t.prepare(t.config(t.Path({str(out)!r})))")
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    (staging,) = tmp_path.iterdir()
    assert staging.name.startswith(".out.staging-") and not out.exists()
    assert [n for n in shard_files(staging) if not n.startswith(".")] == ["train-000000.tar"]
    assert_unfinished(staging)
    units(*[{k: v for k, v in s.items() if k != "kill_at"} for s in specs])
    manifest = prepare(config(out))
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # the leftover staging folder is gone
    assert shard_files(out) == [s["name"] for s in manifest["shards"]] == ["test-000000.tar", "train-000000.tar",
                                                                           "train-000001.tar", "train-000002.tar"]


def test_a_dead_worker_fails_the_run(tmp_path, units):
    units({"split": "train", "samples": 5}, {"split": "train", "samples": 3, "kill_at": 1},
          {"split": "test", "samples": 2})
    with pytest.raises(BrokenProcessPool):
        prepare(config(tmp_path / "out", "data.processes=2"))
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_manifest_is_plain_json_with_the_config(tmp_path, units):
    units({"split": "train", "samples": 2}, {"split": "test", "samples": 1})
    prepare(config(tmp_path / "out", "data.render.width=32"))
    doc = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert doc["config"]["data"]["render"]["width"] == 32 and doc["config"]["data"]["source"] == "synthetic"
