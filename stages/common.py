"""What every stage shares: recipe files and `key=value` overrides into a validated Config, and bad input as a
one-line error."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager

from pipeline.config import Config, load_config
from pipeline.errors import ConfigError


@contextmanager
def exit_on(errors: type[BaseException] | tuple[type[BaseException], ...], code: int) -> Iterator[None]:
    """Turn `errors` raised in the block into `error: <message>` on stderr and exit status `code`: the messages
    name the file, field or setting at fault, a traceback adds nothing for the user."""
    try:
        yield
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(code) from None


def parse_args(argv: list[str] | None = None) -> Config:
    args = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in args):
        print("usage: python -m stages.<name> [recipe.yaml ...] [key=value ...]   (keys: see params.yaml; recipes: "
              "configs/)")
        raise SystemExit(0)
    with exit_on(ConfigError, 2):
        return load_config(args)
