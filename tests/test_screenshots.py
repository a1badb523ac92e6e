"""The MLflow UI in a real browser: a store with a pipeline run and its cells, served on 127.0.0.1 and rendered by
headless Chromium into the two screenshots docs/grid.md shows (slow: it starts a server and a browser)."""

from __future__ import annotations

import shutil

import mlflow
import pytest

from pipeline import tracking
from pipeline.config import load_config
from pipeline.tracking import STAGE_ENV, start_run
from stages import screenshots

pytestmark = pytest.mark.slow


@pytest.mark.skipif(not any(shutil.which(b) for b in screenshots.CHROMIUM),
                    reason="no Chromium here (Debian: apt-get install chromium)")
def test_the_runs_table_and_the_compare_view_render(tmp_path, monkeypatch):
    monkeypatch.setattr(tracking, "_opened", {})
    store = f"sqlite:///{tmp_path / 'mlruns.db'}"
    for cell, variant in (("evaluate_sft@dlm-0", "dlm"), ("evaluate_sft@sap-0", "sap")):
        monkeypatch.setenv(STAGE_ENV, cell)
        cfg = load_config([f"tracking.tracking_uri={store}", f"tracking.tags.variant={variant}"], path=None)
        with start_run(cfg, "evaluate"):
            mlflow.log_metric("test/draft/pdms", 50.0 if variant == "dlm" else 60.0)
    screenshots.main([f"out={tmp_path / 'shots'}", f"store={store}"])
    for name in ("mlflow_runs.png", "mlflow_compare.png"):
        png = (tmp_path / "shots" / name).read_bytes()
        assert png.startswith(b"\x89PNG") and len(png) > 20_000, name  # a rendered page, not a blank one
