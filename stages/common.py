"""What every stage does first: parse `key=value` overrides into a validated Config."""

from __future__ import annotations

import sys

from pipeline.config import Config, ConfigError, load_config


def parse_args(argv: list[str] | None = None) -> Config:
    args = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in args):
        print("usage: python -m stages.<name> [key=value ...]   (keys: see params.yaml)")
        raise SystemExit(0)
    try:
        return load_config(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
