"""Ray for the RL stage's reward workers and the grid runner: join the configured cluster or start a quiet local
instance.

Ray 2.61 turns token authentication on by default. A fresh local instance writes ~/.ray/auth_token unless
RAY_AUTH_TOKEN_PATH (a file that must exist and be non-empty) or RAY_AUTH_TOKEN names one; joining a cluster
needs that cluster's token there (`ray get-auth-token` on its head prints it).

A local instance this driver started goes down with it on every exit Python sees: a normal exit or an exception
(Ray's own atexit hook), SIGTERM and SIGINT (the handlers here). After a SIGKILL its agents linger;
cluster/README.md shows how to find and stop them.
"""

from __future__ import annotations

import functools
import logging
import os
import secrets
import signal
import threading
from pathlib import Path

import ray

log = logging.getLogger(__name__)

_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def connect(address: str = "") -> bool:
    """Make this process a Ray driver. True when this call connected (the caller then owns `ray.shutdown()`).

    Address: RAY_ADDRESS (`ray job submit` sets it; Ray gives it precedence over any argument), else
    `address` (a setting such as rl.ray_address: "auto", "host:port"), else Ray's own lookup: the cluster that a
    `ray start` on this machine
    recorded in its temp dir (so `ray submit` joins the head it runs on), else a new local instance with the
    machine's CPUs and no dashboard.
    """
    if ray.is_initialized():
        return False
    address = os.environ.get("RAY_ADDRESS") or address or None
    before = {sig: signal.getsignal(sig) for sig in _STOP_SIGNALS}  # ray.init puts its own on SIGTERM
    ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING)
    if _started_here():
        _shut_down_on_stop_signals(before)
    return True


def _started_here() -> bool:
    """Whether ray.init started a new instance (its head node is this driver's) rather than joining one. Ray has no
    public call for it: a joined cluster's node is connect-only, never the head."""
    node = ray._private.worker._global_node
    return node is not None and node.is_head()


def _shut_down_on_stop_signals(before: dict) -> None:
    if threading.current_thread() is not threading.main_thread():  # signal.signal works only there
        log.warning("Ray started from a thread other than the main one: SIGTERM and SIGINT will not shut it down")
        return
    for sig, previous in before.items():
        previous = signal.SIG_DFL if previous is None else previous  # None: set outside Python, i.e. the default
        if previous is signal.SIG_IGN:
            signal.signal(sig, signal.SIG_IGN)
        else:
            signal.signal(sig, functools.partial(_shut_down_and_resignal, previous, os.getpid()))


def _shut_down_and_resignal(previous, driver: int, signum: int, frame) -> None:
    """Shut Ray down, then let the signal take the course it had before ray.init: SIGINT raises KeyboardInterrupt,
    SIGTERM ends the process by the signal, so its exit status says so (Ray's own handler exits with status 1).
    A process forked from the driver (a process pool's worker) inherits the handler but not the Ray connection:
    there the signal only takes its old course (ray.shutdown would wait on threads the fork did not copy)."""
    if os.getpid() == driver:
        ray.shutdown()
    signal.signal(signum, previous)
    if callable(previous):
        previous(signum, frame)
    else:
        os.kill(os.getpid(), signum)


def isolated_ray_env(root: str | Path) -> dict[str, str]:
    """Environment that keeps a Ray instance's files under `root` instead of /tmp/ray and ~/.ray.

    RAY_TMPDIR holds sessions, sockets and logs (keep `root` short: Unix socket paths stop at 107 bytes);
    RAY_AUTH_TOKEN_PATH points at a fresh token written under `root`. For tests, benchmarks and CI.
    """
    root = Path(root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    token = root / "auth_token"
    if not token.exists() or not token.read_text().strip():
        token.write_text(secrets.token_hex(32) + "\n")
        token.chmod(0o600)
    return {
        "RAY_TMPDIR": str(root),
        "RAY_AUTH_TOKEN_PATH": str(token),
        "RAY_USAGE_STATS_ENABLED": "0",
    }
