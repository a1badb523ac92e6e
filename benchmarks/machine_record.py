"""The `machine` record a benchmark JSON carries: CPU count, 1-min load at the start and end, platform, Python.
Imported by the bench_*.py scripts, which run with this folder first on sys.path."""

from __future__ import annotations

import os
import platform


def machine_record(load_at_start: float) -> dict:
    return {"cpus": os.cpu_count(), "load_avg_1min_at_start": load_at_start,
            "load_avg_1min_at_end": os.getloadavg()[0],
            "platform": platform.platform(), "python": platform.python_version()}
