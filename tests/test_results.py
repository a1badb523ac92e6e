"""The README's headline results are rendered from the evaluation's files between two markers, the rest of the
page untouched, the same page again on a second run."""

from __future__ import annotations

import json

import pytest

from pipeline.evaluation.results import BEGIN, END, between_markers
from stages import results
from tests.factories import training_samples, write_shards


def test_the_body_goes_between_the_markers_and_nothing_else_changes():
    page = f"# Title\n\nintro\n{BEGIN}\nold table\n{END}\n\nafter\n"
    new = between_markers(page, "| a | b |\n")
    assert new == f"# Title\n\nintro\n{BEGIN}\n| a | b |\n{END}\n\nafter\n"
    assert between_markers(new, "| a | b |") == new
    for bad in ("no markers", f"{END}\n{BEGIN}", f"{BEGIN}{BEGIN}{END}"):
        with pytest.raises(ValueError, match="expected one"):
            between_markers(bad, "x")


def test_the_stage_renders_the_evaluation_table_with_its_provenance(tmp_path, monkeypatch):
    data = write_shards(tmp_path / "shards", training_samples())
    out = tmp_path / "evaluate"
    out.mkdir()
    (out / "table.md").write_text("| Method | PDMS |\n|---|---:|\n| SFT draft | 59.6 |\n")
    (out / "metrics.json").write_text(json.dumps({"samples": 211}))
    readme = tmp_path / "README.md"
    readme.write_text(f"# Front\n\n## Results\n\n{BEGIN}\n{END}\n\nmore text\n")
    monkeypatch.setattr(results, "README", readme)
    results.main([f"data.out={data}", f"eval.out={out}", "eval.checkpoint=outputs/sft/last.ckpt"])
    page = readme.read_text()
    assert page.startswith("# Front\n\n## Results\n\n") and page.endswith(f"{END}\n\nmore text\n")
    body = page.split(BEGIN)[1].split(END)[0]
    assert "| SFT draft | 59.6 |" in body and "211 test scenes" in body and "`outputs/sft/last.ckpt`" in body
    assert json.loads((data / "manifest.json").read_text())["content_hash"][:12] in body
    results.main([f"data.out={data}", f"eval.out={out}", "eval.checkpoint=outputs/sft/last.ckpt"])
    assert readme.read_text() == page
    with pytest.raises(SystemExit):
        results.main([f"data.out={data}", f"eval.out={tmp_path / 'none'}"])
