"""Stage `prepare` writes the same bytes on another CPU: it pins numpy's, OpenBLAS's and libm's code paths
(data_prep.numerics). Another machine is simulated on this one by turning those paths off through the environment,
as a CPU without them would: without the pin, highway-env's episodes here round differently in the last bit and
the shards differ (agent_states.npy, ego_history.npy, lane_points.npy, ...)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

from data_prep.numerics import GLIBC_HWCAPS, MARK, numpy_dispatch_targets, pinned_environment

REPO = Path(__file__).resolve().parent.parent
# intersection-v0's first episode rounds differently both without AVX-512 (numpy's SVML kernels) and with another
# BLAS kernel (the builder's frame changes), so it shows either dependence on a machine that has the other; the
# second is the test split, which prepare requires.
TINY = ["data.highway_env.envs=[intersection-v0]", "data.highway_env.episodes_per_env=2",
        "data.highway_env.test_episodes_per_env=1", "data.processes=1"]
OLDER_CPU = {  # a CPU without AVX-512, with Sandy Bridge BLAS kernels and without FMA (libm's SSE2 builds)
    "NPY_DISABLE_CPU_FEATURES": " ".join(t for t in numpy_dispatch_targets() if "512" in t or t == "X86_V4"),
    "OPENBLAS_CORETYPE": "Sandybridge",
    "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX2_Usable,-FMA_Usable",
}


def _prepare(tmp_path: Path, name: str, cpu: dict[str, str]) -> Path:
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlruns.db'}"
    if not (tmp_path / "mlruns.db").exists():
        MlflowClient(uri).create_experiment("t", artifact_location=(tmp_path / "artifacts").as_uri())
    env = {k: v for k, v in os.environ.items() if k not in (MARK, *OLDER_CPU)}
    out = tmp_path / name
    done = subprocess.run([sys.executable, "-m", "stages.prepare", f"data.out={out}", *TINY,
                           f"tracking.tracking_uri={uri}", "tracking.experiment=t"],
                          cwd=REPO, env={**env, **cpu, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"},
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def test_prepare_writes_the_same_bytes_on_a_cpu_without_avx512_fma_or_the_same_blas_kernel(tmp_path):
    here, older = _prepare(tmp_path, "here", {}), _prepare(tmp_path, "older", OLDER_CPU)
    names = sorted(p.name for p in here.iterdir())
    assert "manifest.json" in names and any(n.endswith(".tar") for n in names)
    assert sorted(p.name for p in older.iterdir()) == names
    for name in sorted(names, key=lambda n: n == "manifest.json"):  # the manifest last: it names no folder
        assert (older / name).read_bytes() == (here / name).read_bytes(), name


def test_a_pinned_process_runs_numpys_baseline_openblas_nehalem_and_libm_without_fma():
    env = pinned_environment({"PATH": os.environ.get("PATH", ""), "GLIBC_TUNABLES": "glibc.malloc.arena_max=2"})
    script = ("from data_prep.numerics import numpy_dispatch_targets as t; "
              "from numpy._core._multiarray_umath import __cpu_features__ as f; "
              "print([x for x in t() if f[x]])")
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"  # no dispatched target left on
    if platform.machine().lower() in ("x86_64", "amd64"):
        assert env["OPENBLAS_CORETYPE"] == "Nehalem"
        assert env["GLIBC_TUNABLES"] == f"glibc.malloc.arena_max=2:{GLIBC_HWCAPS}"  # a user's own tunables kept
