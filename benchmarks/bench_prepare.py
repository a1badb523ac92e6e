"""Throughput of `prepare`'s parts for one source, on one core: building Samples (without and with rendered
cameras), encoding them, reading them back, and the bytes a sample takes in a shard.

    .venv/bin/python benchmarks/bench_prepare.py [--source highway_env] [--max-files 2] [key=value ...]

Writes outputs/benchmarks/prepare_<source>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from data_prep import shards, sources
from data_prep.skips import SkipReport
from pipeline.config import load_config, to_dict

REPO = Path(__file__).resolve().parent.parent


def build(cfg, units) -> tuple[list, float, dict]:
    source = sources.get_source(cfg.data.source)
    report = SkipReport(cfg.data.on_error)
    start = time.perf_counter()
    samples = [s for unit in units for s in source.unit_samples(unit, cfg, report)]
    return samples, time.perf_counter() - start, report.as_dict()["counts"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", default="highway_env")
    parser.add_argument("--max-files", type=int, default=2, help="work units to build (0 = all)")
    parser.add_argument("overrides", nargs="*", help="config overrides, key=value")
    args = parser.parse_args()
    base = [f"data.source={args.source}", *args.overrides]
    cfg = load_config(base + ["data.render.enabled=true"])
    plain_cfg = load_config(base + ["data.render.enabled=false"])

    units = list(sources.get_source(args.source).work_units(cfg))
    units = units[: args.max_files] if args.max_files > 0 else units
    build(plain_cfg, units[:1])  # warm-up: imports and one-time set-up stay out of the timings
    plain, plain_s, _ = build(plain_cfg, units)
    rendered, rendered_s, skipped = build(cfg, units)
    if not rendered:
        raise SystemExit(f"{args.source}: the {len(units)} work units gave no samples (skipped: {skipped})")

    start = time.perf_counter()
    encoded = [shards.encode_sample(s) for s in rendered]
    encode_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        with shards.DatasetWriter(tmp, cfg.data.samples_per_shard) as writer:
            for e in encoded:
                writer.write(e)
            manifest = writer.finish({"data": to_dict(cfg)["data"]}, {"counts": skipped, "examples": {}})
        start = time.perf_counter()
        n_read = sum(1 for split in shards.SPLITS for _ in shards.read_samples(tmp, split))
        read_s = time.perf_counter() - start
    n = len(rendered)
    shard_bytes = sum(s["bytes"] for s in manifest["shards"])
    camera_bytes = sum(len(v) for e in encoded for k, v in e.members.items() if k.startswith("cam"))
    result = {
        "source": args.source,
        "overrides": args.overrides,
        "work_units": len(units),
        "samples": n,
        "samples_per_split": {s: v["samples"] for s, v in manifest["splits"].items()},
        "skipped": skipped,
        "build_samples_per_s": len(plain) / plain_s,
        "build_and_render_samples_per_s": n / rendered_s,
        "render_ms_per_sample": 1000 * (rendered_s - plain_s) / n,
        "encode_samples_per_s": n / encode_s,
        "read_samples_per_s": n_read / read_s,
        "bytes_per_sample": shard_bytes / n,
        "camera_bytes_per_sample": camera_bytes / n,
        "render_size": [cfg.data.render.height, cfg.data.render.width],
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
    }
    out = REPO / "outputs" / "benchmarks" / f"prepare_{args.source}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    for k, v in result.items():
        print(f"{k:32s} {v:.1f}" if isinstance(v, float) else f"{k:32s} {v}")
    print(f"-> {out}")


if __name__ == "__main__":
    main()
