"""Stage `closed_loop`: the planners drive their own plans through the held-out highway-env episodes against
reactive (or replayed) traffic, next to the IDM expert and PDM-Closed; every 0.5 s frame is scored by the NAVSIM
formula on what the ego then did (pipeline.closed_loop, docs/closed_loop.md).

    python -m stages.closed_loop [key=value ...]   e.g. closed_loop.traffic=[reactive,replay] closed_loop.processes=1

Writes metrics.json, table.md, episodes.csv and figures/ (the ASD trade-off, frame strips) under closed_loop.out and
logs the same to MLflow. Only the highway_env source can be driven closed loop.
"""

from __future__ import annotations

import csv
import io
import sys
import time
from pathlib import Path

from tqdm import tqdm

from pipeline.closed_loop.metrics import FLAGS, SUB_SCORES
from pipeline.closed_loop.report import cells, comparisons, markdown, png, tradeoff_figure
from pipeline.closed_loop.run import experiment_tasks, run_experiment
from pipeline.config import Config
from pipeline.errors import ConfigError
from pipeline.io import atomic_write_bytes, atomic_write_json
from pipeline.tracking import open_store
from stages.common import exit_on, parse_args


def _episodes_csv(scores) -> bytes:
    buf = io.StringIO()
    fields = ["traffic", "driver", "episode", "env_id", "frames", "pdms", *SUB_SCORES[:-1], *FLAGS, "progress_ratio",
              "ended", "error"]
    writer = csv.DictWriter(buf, fields)
    writer.writeheader()
    for s in scores:
        writer.writerow({"traffic": s.traffic, "driver": s.driver, "episode": s.episode, "env_id": s.env_id,
                         "frames": len(s.frames), "pdms": round(s.pdms, 6),
                         **{k: round(s.mean(k), 6) for k in SUB_SCORES[:-1]}, **s.flags,
                         "progress_ratio": round(s.progress_ratio, 6), "ended": s.ended or "",
                         "error": s.error or ""})
    return buf.getvalue().encode()


def _log_run(cfg: Config, metrics: dict, files: list[Path]) -> None:
    import mlflow

    from pipeline.tracking import metric_names, start_run

    with start_run(cfg, "closed_loop", tags={"checkpoints": ",".join(cfg.closed_loop.checkpoints)}):
        mlflow.log_metrics(metric_names(metrics, "closed_loop"))
        for path in files:
            folder = path.parent.relative_to(cfg.closed_loop.out).as_posix()
            mlflow.log_artifact(str(path), artifact_path=None if folder == "." else folder)


def main(argv: list[str] | None = None) -> None:
    cfg = parse_args(argv)
    cl = cfg.closed_loop
    out = Path(cl.out)
    with exit_on():
        if cfg.data.source != "highway_env":
            raise ConfigError(f"data.source={cfg.data.source}: closed loop drives highway-env episodes only "
                              "(data.source=highway_env)")
        open_store(cfg)
        for checkpoint in cl.checkpoints:
            if not Path(checkpoint).is_file():
                raise FileNotFoundError(f"closed_loop.checkpoints: {checkpoint} does not exist")
        start = time.perf_counter()
        tasks = experiment_tasks(cfg)
        with tqdm(total=len(tasks), desc="closed loop", unit="task", file=sys.stderr) as bar:
            outcome = run_experiment(cfg, tasks, bar.update)
    seconds = time.perf_counter() - start
    results, open_loop = outcome.episodes, outcome.open_loop
    scores = [s for r in results for s in r.scores]
    grouped = cells(scores)
    summaries = {(c.traffic, c.driver): c.summary(cl.bootstrap_resamples, cl.seed) for c in grouped}
    compared = comparisons(grouped, cl.bootstrap_resamples, cl.seed)
    table = markdown(summaries, compared, open_loop)
    metrics = {"episodes": len(results), "seconds": seconds,
               "cells": {f"{t}/{d}": s for (t, d), s in summaries.items()},
               "comparisons": {f"{c['traffic']}/{c['driver']}_vs_{c['against']}": c for c in compared},
               "open_loop_asd_cost": open_loop}
    files = {out / "metrics.json": None, out / "table.md": table.encode(), out / "episodes.csv": _episodes_csv(scores),
             out / "figures" / "closed_loop_tradeoff.png": png(tradeoff_figure(summaries, compared, open_loop))}
    for r in results:
        files.update({out / "figures" / name: data for name, data in r.strips.items()})
    atomic_write_json(out / "metrics.json", metrics)
    for path, data in files.items():
        if data is not None:
            atomic_write_bytes(path, data)
    print(table, end="")
    print(f"{len(results)} episodes x {len(grouped)} cells in {seconds:.0f} s -> {out}", file=sys.stderr)
    _log_run(cfg, metrics, list(files))


if __name__ == "__main__":
    main()
