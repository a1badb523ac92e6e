"""Stage `prepare`: scenes of `data.source` -> webdataset shards and manifest.json in `data.out`.

    python -m stages.prepare [--force] [recipe.yaml ...] [key=value ...]

The source's work units run in a process pool (`data.processes`) whose workers die with the stage (Linux); their
samples are written in unit order, so the same config gives byte-identical shards, on any x86-64 machine with the
same packages and glibc: run as a command, the stage first re-runs itself with numpy's, OpenBLAS's and libm's
CPU-specific code paths turned off (data_prep.numerics), since highway-env's simulation rounds differently on each.
The manifest records the `data` config less `out` and `processes`, which change no shard, and the fingerprint of
the input files (data_prep.inputs). A finished output made with the same config from the same input files is left
as it is unless --force is given. The new output is written beside the old one and replaces it whole only once
complete (data_prep.shards.staged_folder): a failed or killed run leaves the old one as it was. Both splits must
get samples (with data.split=test, every sample goes to the test split, which alone must get some): an empty one is
a DataError naming it.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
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
from data_prep.inputs import input_fingerprint
from data_prep.skips import SkipReport
from pipeline.config import Config, SplitRule, to_dict
from pipeline.errors import ConfigError, DataError
from pipeline.tracking import open_store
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
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _init_worker(cfg: Config) -> None:
    global _worker_cfg
    _worker_cfg = cfg


def _init_pool_worker(cfg: Config) -> None:
    _die_with_parent()
    _init_worker(cfg)


def _die_with_parent() -> None:
    """Have the kernel kill this pool worker when its parent dies, so that a killed prepare (kill -9 included)
    leaves no workers behind: Linux's prctl(PR_SET_PDEATHSIG); elsewhere nothing is done. SIGKILL, since a worker
    holds nothing to clean up (its results were for the parent, which is gone) and no library's handler may keep it
    alive. The signal comes when the thread that forked the worker ends: ProcessPoolExecutor forks its workers in
    the thread that submits the work, here the one running `prepare`."""
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent:  # the parent died before the request was made
        os._exit(1)


def _run_unit(unit: Any) -> _UnitResult:
    """One work unit -> its encoded samples. A DataError that escapes the source drops the whole unit, one that
    encoding a sample raises (a value float32 cannot hold) drops that sample: counted by its reason
    (on_error=skip), or the run stops (raise)."""
    cfg = _worker_cfg
    report = SkipReport(cfg.data.on_error)
    samples = []
    try:
        for sample in sources.get_source(cfg.data.source).unit_samples(unit, cfg, report):
            if cfg.data.split is SplitRule.test:
                sample.meta["split"] = "test"
            try:
                samples.append(shards.encode_sample(sample))
            except DataError as err:
                report.handle(err)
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
    with ProcessPoolExecutor(min(processes, len(units)), initializer=_init_pool_worker, initargs=(cfg,)) as pool:
        try:
            yield pool.map(_run_unit, units)
        finally:
            pool.shutdown(wait=False, cancel_futures=True)


def prepare(cfg: Config, force: bool = False) -> dict:
    """Write the shards and manifest for `cfg.data` (unless they are current); returns the manifest."""
    config = {"data": {k: v for k, v in to_dict(cfg)["data"].items() if k not in _NOT_CONTENT},
              "inputs": input_fingerprint(cfg.data)}
    out = cfg.data.out
    shards.remove_leftovers(out)
    if not force and shards.is_current(out, config):
        print(f"{out}: up to date (same data config, input files and content hash); --force rewrites it",
              file=sys.stderr)
        return shards.read_manifest(out)
    report = SkipReport(cfg.data.on_error)
    units = list(sources.get_source(cfg.data.source).work_units(cfg))
    if cfg.data.max_files > 0:
        units = units[: cfg.data.max_files]
    if not units:
        raise ConfigError(f"data.source={cfg.data.source}: no work units (data.root='{cfg.data.root}')")
    with shards.staged_folder(out) as staging, shards.DatasetWriter(staging, cfg.data.samples_per_shard) as writer:
        with _unit_results(cfg, units) as results, tqdm(total=len(units), desc=f"prepare {cfg.data.source}",
                                                        unit="unit", file=sys.stderr) as progress:
            for result in results:
                if result.error is not None:
                    raise DataError(*result.error)
                for sample in result.samples:
                    writer.write(sample)
                report.merge(result.report)
                progress.set_postfix(writer.counts(), refresh=False)
                progress.update()
        _require_every_split(cfg, writer.counts(), report)
        return writer.finish(config, report.as_dict())


def _require_every_split(cfg: Config, counts: dict[str, int], report: SkipReport) -> None:
    """Training needs a train split and evaluation a test split: an empty one is an error naming it and the input
    (a data.split=test folder has only a test split)."""
    for split in shards.SPLITS if cfg.data.split is SplitRule.source else ("test",):
        if counts[split] == 0:
            skipped = ", ".join(f"{n} {reason}" for reason, n in sorted(report.counts.items())) or "none"
            raise DataError(cfg.data.root or f"data.source={cfg.data.source}", f"splits.{split}",
                            f"at least one {split} sample from data.source={cfg.data.source}, got none ("
                            + "; ".join(f"{s}: {n}" for s, n in counts.items()) + f" samples; skipped: {skipped})",
                            reason="empty_split")


def _log_run(cfg: Config, manifest: dict, seconds: float) -> None:
    import mlflow

    from pipeline.tracking import metric_names, start_run

    samples = {s: v["samples"] for s, v in manifest["splits"].items()}
    total_bytes = sum(s["bytes"] for s in manifest["shards"])
    with start_run(cfg, "prepare", tags={"data.content_hash": manifest["content_hash"]}):
        mlflow.log_metrics(metric_names({"samples": samples, "skipped": sum(manifest["skipped"]["counts"].values()),
                                         "bytes_per_sample": total_bytes / max(1, sum(samples.values())),
                                         "seconds": seconds}, "data"))
        mlflow.log_dict(manifest, "manifest.json")


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    force = "--force" in args
    cfg = parse_args([a for a in args if a != "--force"])
    start = time.perf_counter()
    with exit_on():
        open_store(cfg)  # the MLflow store answers, before any work
        manifest = prepare(cfg, force=force)
    seconds = time.perf_counter() - start
    splits = "; ".join(f"{s}: {manifest['splits'][s]['samples']} samples in {manifest['splits'][s]['shards']} shards"
                       for s in shards.SPLITS)
    skipped = sum(manifest["skipped"]["counts"].values())
    print(f"{cfg.data.out}: {splits}; {skipped} skipped; {seconds:.1f} s; content hash {manifest['content_hash'][:16]}")
    _log_run(cfg, manifest, seconds)


if __name__ == "__main__":
    main()
