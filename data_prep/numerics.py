"""CPU-independent numerics for `prepare`: the process environment under which the same config gives the same bytes
on every x86-64 machine (with the same packages and the same glibc).

Three libraries in the path choose, as they load, code for the CPU they run on, and the variants round differently
in the last bit:
- numpy dispatches its ufuncs by CPU level. On AVX-512 (X86_V4) its float64 tan, arctan, arcsin, arccos, arctan2,
  power, exp, log, ... are Intel SVML kernels, elsewhere they call libm (tanh and the float32 functions also have
  AVX2 kernels). Disabled by NPY_DISABLE_CPU_FEATURES, here every target this numpy build dispatches to.
- OpenBLAS (behind numpy's dot, matmul, linalg.norm of vectors) picks a kernel per core type: Skylake-X's dot
  products differ from Haswell's (even of 2-vectors), FMA cores' matrix products from older cores'. Fixed by
  OPENBLAS_CORETYPE.
- glibc's libm uses FMA builds of sin, cos, tan, atan, exp, log, pow where the CPU has FMA and AVX2 (FMA4 ones on
  AMD's Bulldozer family), which differ from its SSE2 builds. Turned off through GLIBC_TUNABLES.
highway-env's simulator calls all three at every step (IDM's np.power, the steering controller's np.arcsin and
np.arctan, the bicycle model's np.arctan(np.tan(delta) / 2), lane coordinates by np.dot), so an episode's float64
trajectories differ between machines by ~1e-14 relative; float32 storage rounds that away except where a value is
rounding noise around zero (a lateral offset of 1e-13 m on a straight road), which it keeps, bit for bit.

Under `pinned_environment()` a process runs only what every x86-64-v2 CPU runs (numpy's baseline, OpenBLAS's
Nehalem kernels, libm's SSE2 builds); it costs no measurable time (the simulator is bound by Python's overhead).
The settings are read as the libraries load (glibc's at process start), so they need a new process:
`exec_pinned()` re-runs the current command under them. `prepare()` called in a process of one's own (a test, a
notebook) computes with whatever that process loaded. Other architectures (aarch64) and other versions of numpy,
OpenBLAS or glibc compute differently however they are pinned.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

MARK = "REFLECTDRIVE_PINNED_NUMERICS"  # set in a pinned process: it is not re-run again
OPENBLAS_CORETYPE = "Nehalem"  # SSE4.2 kernels: numpy's own x86 baseline (x86-64-v2) requires them already
# libm's FMA and FMA4 builds off. glibc >= 2.33 names the features, older ones their *_Usable bits; glibc ignores the
# names it does not know.
GLIBC_HWCAPS = "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX2_Usable,-FMA_Usable,-FMA4_Usable"


def numpy_dispatch_targets() -> list[str]:
    """The CPU targets this numpy build dispatches to at run time (beyond its compiled-in baseline)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__
    except ImportError:  # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_dispatch__
    return list(__cpu_dispatch__)


def pinned_environment(environ: dict[str, str] | None = None) -> dict[str, str]:
    """`environ` (default: this process's) with the CPU-dependent code paths of numpy, OpenBLAS and libm turned off."""
    env = dict(os.environ if environ is None else environ)
    env["NPY_DISABLE_CPU_FEATURES"] = " ".join(numpy_dispatch_targets())
    if platform.machine().lower() in ("x86_64", "amd64"):
        env["OPENBLAS_CORETYPE"] = OPENBLAS_CORETYPE
        tunables = env.get("GLIBC_TUNABLES")
        env["GLIBC_TUNABLES"] = f"{tunables}:{GLIBC_HWCAPS}" if tunables else GLIBC_HWCAPS
    env[MARK] = "1"
    return env


def is_pinned() -> bool:
    return os.environ.get(MARK) == "1"


def exec_pinned() -> None:
    """Unless this process is pinned already: run this command line again under `pinned_environment()`, in place of
    this process on POSIX (exec: same pid, this call does not return), elsewhere as a child whose exit status
    becomes this one's. Call it before numpy is imported, or its import here is wasted."""
    if is_pinned():
        return
    env = pinned_environment()
    args = [sys.executable, *sys.orig_argv[1:]]
    sys.stdout.flush()
    sys.stderr.flush()
    if os.name == "posix":
        os.execve(sys.executable, args, env)
    sys.exit(subprocess.call(args, env=env))
