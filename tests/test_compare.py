"""Pairing two evaluations scene by scene: hand-computed differences and intervals, alignment by key, and clear
errors for files that cannot be paired."""

import csv
import json

import numpy as np
import pytest

from pipeline.evaluation.baselines import METRICS
from pipeline.evaluation.compare import baselines_agree, compare, read_scenes, restrict_frames
from stages import compare as compare_cli

METHODS = ("human", "constant_velocity", "pdm_closed", "draft", "autoedit")


def write_scenes(path, keys, groups, scores, baseline=0.5, frames=None):
    """scenes.csv with every metric of a planner row set to scores[method][i], every baseline's to `baseline`;
    with `frames`, each scene's frame kind (older files have no such column)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        kinds = ["frame"] if frames else []
        writer.writerow(["key", "group", *kinds, *(f"{m}.{x}" for m in METHODS for x in METRICS), "goals_valid"])
        for i, (key, group) in enumerate(zip(keys, groups)):
            values = [scores[m][i] if m in scores else baseline for m in METHODS for _ in METRICS]
            writer.writerow([key, group, *([frames[i]] if frames else []), *values, 6])
    return path


KEYS, GROUPS = ["s0", "s1", "s2", "s3"], ["log|1", "log|1", "log|2", "log|2"]


def test_a_constant_gain_is_a_point_interval_whatever_the_row_order(tmp_path):
    a = write_scenes(tmp_path / "a/scenes.csv", KEYS, GROUPS, {"draft": [0.2, 0.4, 0.6, 0.8],
                                                               "autoedit": [0.3, 0.5, 0.7, 0.9]})
    order = [2, 0, 3, 1]  # B lists the same scenes in another order
    b = write_scenes(tmp_path / "b/scenes.csv", [KEYS[i] for i in order], [GROUPS[i] for i in order],
                     {"draft": [[0.3, 0.5, 0.7, 0.9][i] for i in order], "autoedit": [[0.3, 0.5, 0.7, 0.9][i]
                                                                                       for i in order]})
    result = compare(read_scenes(a.parent), read_scenes(b), resamples=200)
    assert list(result) == ["draft", "autoedit"]  # baselines are not compared
    assert result["draft"].mean == pytest.approx(0.1) and result["draft"].clusters == 2
    assert result["draft"].low == pytest.approx(0.1) and result["draft"].high == pytest.approx(0.1)
    assert result["autoedit"].mean == pytest.approx(0.0) and result["autoedit"].high == pytest.approx(0.0)
    assert baselines_agree(read_scenes(a), read_scenes(b))


def test_frames_keeps_the_scenes_run_b_planned_as_that_kind(tmp_path):
    a = write_scenes(tmp_path / "a/scenes.csv", KEYS, GROUPS, {"draft": [0.2, 0.4, 0.6, 0.8]})
    b = write_scenes(tmp_path / "b/scenes.csv", KEYS, GROUPS, {"draft": [0.2, 0.1, 0.6, 0.5]},
                     frames=["full", "lite", "full", "lite"])
    assert read_scenes(a).frames == ["full"] * 4
    lite_a, lite_b = restrict_frames(read_scenes(a), read_scenes(b), "lite")
    assert lite_a.keys == lite_b.keys == ["s1", "s3"] and lite_b.frames == ["lite", "lite"]
    result = compare(lite_a, lite_b, resamples=100)
    assert result["draft"].mean == pytest.approx(-0.3) and result["draft"].clusters == 2
    assert compare(*restrict_frames(read_scenes(a), read_scenes(b), "full"), resamples=100)["draft"].mean == 0.0
    with pytest.raises(ValueError, match="no lite frames"):
        restrict_frames(read_scenes(b), read_scenes(a), "lite")
    with pytest.raises(ValueError, match="frames: expected all or one of"):
        restrict_frames(read_scenes(a), read_scenes(b), "half")


def test_two_clusters_hand_case(tmp_path):
    # B gains 0 on ego 1's scenes and 1 on ego 2's: resampled means are 0, 1/2 or 1 with odds 1/4, 1/2, 1/4,
    # so the 95% interval spans [0, 1] around the mean 1/2.
    a = write_scenes(tmp_path / "a.csv", KEYS, GROUPS, {"draft": [0.0] * 4, "autoedit": [0.0] * 4})
    b = write_scenes(tmp_path / "b.csv", KEYS, GROUPS, {"draft": [0.0, 0.0, 1.0, 1.0], "autoedit": [0.0] * 4})
    d = compare(read_scenes(a), read_scenes(b), resamples=2000)["draft"]
    assert (d.mean, d.low, d.high) == pytest.approx((0.5, 0.0, 1.0))
    # a sub-score instead of PDMS
    assert compare(read_scenes(a), read_scenes(b), resamples=10, metric="dac")["draft"].mean == pytest.approx(0.5)


def test_scenes_that_cannot_be_paired_are_named(tmp_path):
    a = read_scenes(write_scenes(tmp_path / "a.csv", KEYS, GROUPS, {"draft": [0.1] * 4}))
    fewer = read_scenes(write_scenes(tmp_path / "b.csv", KEYS[:3], GROUPS[:3], {"draft": [0.1] * 3}))
    with pytest.raises(ValueError, match=r"a.csv and .*b.csv: expected the same test scenes, 1 are only in the first"):
        compare(a, fewer)
    regrouped = read_scenes(write_scenes(tmp_path / "c.csv", KEYS, ["log|1"] * 4, {"draft": [0.1] * 4}))
    with pytest.raises(ValueError, match="scene s2 is in cluster 'log|2' in the first and 'log|1'"):
        compare(a, regrouped)
    with pytest.raises(ValueError, match="metric: expected one of"):
        compare(a, a, metric="score")
    other_scorer = read_scenes(write_scenes(tmp_path / "d.csv", KEYS, GROUPS, {"draft": [0.1] * 4}, baseline=0.4))
    assert not baselines_agree(a, other_scorer) and baselines_agree(a, a)


def test_bad_files_name_the_file_line_and_column(tmp_path):
    with pytest.raises(FileNotFoundError, match="no per-scene scores"):
        read_scenes(tmp_path)
    bad = write_scenes(tmp_path / "bad.csv", KEYS, GROUPS, {"draft": [0.1, 0.2, 1.5, 0.1]})
    with pytest.raises(ValueError, match=r"bad.csv: line 4, column draft.nc: expected a score in \[0, 1\], got '1.5'"):
        read_scenes(bad)
    nan = write_scenes(tmp_path / "nan.csv", KEYS, GROUPS, {"draft": [0.1, float("nan"), 0.1, 0.1]})
    with pytest.raises(ValueError, match="line 3, column draft.nc"):
        read_scenes(nan)
    repeated = write_scenes(tmp_path / "rep.csv", ["s0", "s0", "s1", "s2"], GROUPS, {"draft": [0.1] * 4})
    with pytest.raises(ValueError, match="column key: expected each scene once, 1 keys repeat"):
        read_scenes(repeated)
    (tmp_path / "cols.csv").write_text("key,draft.pdms\ns0,0.5\n")
    with pytest.raises(ValueError, match="cols.csv: expected the columns key, group"):
        read_scenes(tmp_path / "cols.csv")
    (tmp_path / "empty.csv").write_text("key,group,draft.pdms\n")
    with pytest.raises(ValueError, match="empty.csv: no scenes"):
        read_scenes(tmp_path / "empty.csv")


def test_cli_prints_and_writes_the_comparison(tmp_path, capsys):
    a = write_scenes(tmp_path / "a/scenes.csv", KEYS, GROUPS, {"draft": [0.5] * 4, "autoedit": [0.5] * 4})
    b = write_scenes(tmp_path / "b/scenes.csv", KEYS, GROUPS, {"draft": [0.6] * 4, "autoedit": [0.4] * 4})
    out = tmp_path / "cmp.json"
    compare_cli.main([str(a.parent), str(b.parent), "resamples=50", f"out={out}"])
    text = capsys.readouterr().out
    assert "4 scenes, 2 egos; pdms x100" in text
    assert "| draft | 50.0 | 60.0 | +10.0 [+10.0, +10.0] |" in text
    assert "| autoedit | 50.0 | 40.0 | -10.0 [-10.0, -10.0] |" in text
    saved = json.loads(out.read_text())
    assert saved["scenes"] == 4 and saved["rows"]["draft"]["b_minus_a"]["mean"] == pytest.approx(10.0)
    assert np.isclose(saved["rows"]["autoedit"]["a"], 50.0)
    for args, message in (([str(a)], "expected two evaluation folders"),
                          ([str(a), str(b), "samples=3"], "unknown option 'samples'"),
                          ([str(a), str(b), "resamples=many"], "resamples=many: expected a whole number"),
                          ([str(a), str(b), "resamples=0"], "resamples: expected >= 1")):
        with pytest.raises(SystemExit) as stop:
            compare_cli.main(args)
        assert stop.value.code == 2 and message in capsys.readouterr().err
