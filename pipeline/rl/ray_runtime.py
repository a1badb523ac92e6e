"""Ray for the RL stage: join the configured cluster or start a quiet local instance.

Ray 2.61 turns token authentication on by default. A fresh local instance writes ~/.ray/auth_token unless
RAY_AUTH_TOKEN_PATH (a file that must exist and be non-empty) or RAY_AUTH_TOKEN names one; joining a cluster
needs that cluster's token there (`ray get-auth-token` on its head prints it).
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path

import ray

from pipeline.config import RLConfig


def connect(rl: RLConfig) -> bool:
    """Make this process a Ray driver. True when this call connected (the caller then owns `ray.shutdown()`).

    Address: RAY_ADDRESS (`ray job submit` sets it; Ray gives it precedence over any argument), else
    `rl.ray_address` ("auto", "host:port"), else Ray's own lookup: the cluster that a `ray start` on this machine
    recorded in its temp dir (so `ray submit` joins the head it runs on), else a new local instance with the
    machine's CPUs and no dashboard.
    """
    if ray.is_initialized():
        return False
    address = os.environ.get("RAY_ADDRESS") or rl.ray_address or None
    ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING)
    return True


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
