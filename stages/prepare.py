"""Stage `prepare`: scenes of `data.source` -> webdataset shards and manifest.json in `data.out`.

    python -m stages.prepare [--force] [recipe.yaml ...] [key=value ...]

The source's work units run in a process pool (`data.processes`); their samples are written in unit order,
so the same config gives byte-identical shards, on any x86-64 machine with the same packages and glibc: run as a
command, the stage first re-runs itself with numpy's, OpenBLAS's and libm's CPU-specific code paths turned off
(data_prep.numerics), since highway-env's simulation rounds differently on each. The manifest records the `data`
config less `out` and `processes`, which change no shard. A finished output made with the same `data` config is
left as it is unless --force is given.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time

if __name__ == "__main__":  # before numpy is loaded: its settings are read at import (ruff: E402 below)
    from data_prep.numerics import exec_pinned

    exec_pinned()

from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

from data_prep import shards, sources
from data_prep.skips import SkipReport
from pipeline.config import Config, to_dict
from pipeline.errors import ConfigError, DataError
from stages.common import exit_on, parse_args

# `data` settings that only say where to write and how many processes to use: not in the manifest, so that they
# change no byte of the output (nor make a rerun with another process count redo the work).
_NOT_CONTENT = ("out", "processes")


@dataclass
class _UnitResult:
    samples: list[shards.EncodedSample] = field(default_factory=list)
    report: SkipReport | None = None
    error: tuple | None = None  # DataError's (file, field, expected, reason): DataError itself does not unpickle


_worker_cfg: Config | None = None


def _init_worker(cfg: Config) -> None:
    global _worker_cfg
    _worker_cfg = cfg


def _run_unit(unit: Any) -> _UnitResult:
    """One work unit -> its encoded samples. A DataError that escapes the source drops the whole unit
    (on_error=skip, counted by its reason) or stops the run (raise)."""
    cfg = _worker_cfg
    report = SkipReport(cfg.data.on_error)
    try:
        samples = [shards.encode_sample(s) for s in sources.get_source(cfg.data.source).unit_samples(unit, cfg, report)]
    except DataError as err:
        if report.on_error == "raise":
            return _UnitResult(error=(err.file, err.field, err.expected, err.reason))
        report.handle(err)
        samples = []
    return _UnitResult(samples=samples, report=report)


@contextlib.contextmanager
def _unit_results(cfg: Config, units: list) -> Iterator[Iterator[_UnitResult]]:
    """Results in unit order, from a process pool (or in-process for one process or unit). A worker that dies
    raises BrokenProcessPool here rather than hanging the run."""
    processes = cfg.data.processes or len(os.sched_getaffinity(0))
    if processes == 1 or len(units) <= 1:
        _init_worker(cfg)
        yield map(_run_unit, units)
        return
    with ProcessPoolExecutor(min(processes, len(units)), initializer=_init_worker, initargs=(cfg,)) as pool:
        try:
            yield pool.map(_run_unit, units)
        finally:
            pool.shutdown(wait=False, cancel_futures=True)


def _merge(total: SkipReport, part: SkipReport) -> None:
    total.counts.update(part.counts)
    for reason, message in part.examples.items():
        total.examples.setdefault(reason, message)


def prepare(cfg: Config, force: bool = False) -> dict:
    """Write the shards and manifest for `cfg.data` (unless they are current); returns the manifest."""
    config = {"data": {k: v for k, v in to_dict(cfg)["data"].items() if k not in _NOT_CONTENT}}
    out = cfg.data.out
    if not force and shards.is_current(out, config):
        print(f"{out}: up to date (same data config and content hash); --force rewrites it", file=sys.stderr)
        return shards.read_manifest(out)
    report = SkipReport(cfg.data.on_error)
    units = list(sources.get_source(cfg.data.source).work_units(cfg))
    if cfg.data.max_files > 0:
        units = units[: cfg.data.max_files]
    if not units:
        raise ConfigError(f"data.source={cfg.data.source}: no work units (data.root='{cfg.data.root}')")
    with shards.DatasetWriter(out, cfg.data.samples_per_shard) as writer, _unit_results(cfg, units) as results:
        with tqdm(total=len(units), desc=f"prepare {cfg.data.source}", unit="unit", file=sys.stderr) as progress:
            for result in results:
                if result.error is not None:
                    raise DataError(*result.error)
                for sample in result.samples:
                    writer.write(sample)
                _merge(report, result.report)
                progress.set_postfix(writer.counts(), refresh=False)
                progress.update()
        return writer.finish(config, report.as_dict())


def _log_run(cfg: Config, manifest: dict, seconds: float) -> None:
    import mlflow

    from pipeline.tracking import start_run

    samples = {s: v["samples"] for s, v in manifest["splits"].items()}
    total_bytes = sum(s["bytes"] for s in manifest["shards"])
    with start_run(cfg, "prepare", tags={"data.content_hash": manifest["content_hash"]}):
        mlflow.log_metrics({**{f"samples_{s}": n for s, n in samples.items()},
                            "skipped": sum(manifest["skipped"]["counts"].values()),
                            "bytes_per_sample": total_bytes / max(1, sum(samples.values())),
                            "seconds": seconds})
        mlflow.log_dict(manifest, "manifest.json")


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    force = "--force" in args
    cfg = parse_args([a for a in args if a != "--force"])
    start = time.perf_counter()
    with exit_on((DataError, ConfigError), 1):
        manifest = prepare(cfg, force=force)
    seconds = time.perf_counter() - start
    splits = "; ".join(f"{s}: {manifest['splits'][s]['samples']} samples in {manifest['splits'][s]['shards']} shards"
                       for s in shards.SPLITS)
    skipped = sum(manifest["skipped"]["counts"].values())
    print(f"{cfg.data.out}: {splits}; {skipped} skipped; {seconds:.1f} s; content hash {manifest['content_hash'][:16]}")
    _log_run(cfg, manifest, seconds)


if __name__ == "__main__":
    main()
