"""What every stage shares: recipe files and `key=value` overrides into a validated Config, and bad input or bad
settings as one line naming the file, field or setting at fault (exit status 2)."""

from __future__ import annotations

import re
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from omegaconf import OmegaConf

from pipeline.config import RECIPE_SUFFIXES, Config, flat_params, load_config
from pipeline.errors import ConfigError, DataError

# What a user can get wrong: settings, input files (shards, checkpoints, scenes), a path that is not there.
USER_ERRORS = (ConfigError, DataError, FileNotFoundError)
USER_ERROR_STATUS = 2
# torch's DataLoader re-raises a worker's exception as a RuntimeError holding the worker's traceback, whose last
# line is the original "module.Class: message".
_IN_WORKER = re.compile(r"Caught (\w+) in DataLoader worker process")


def user_message(error: BaseException, errors: tuple[type[BaseException], ...] = USER_ERRORS) -> str | None:
    """The one line to show for a user error (unwrapped from a DataLoader worker's traceback), None otherwise."""
    if isinstance(error, errors):
        return str(error)
    names = {e.__name__ for e in errors} | {c.__name__ for e in errors for c in e.__subclasses__()}
    text = str(error)
    found = _IN_WORKER.search(text)
    if isinstance(error, RuntimeError) and found and found.group(1) in names:
        last = [line for line in text.splitlines() if line.strip()][-1]
        return last.split(": ", 1)[1] if ": " in last else last
    return None


@contextmanager
def exit_on(errors: tuple[type[BaseException], ...] = USER_ERRORS, code: int = USER_ERROR_STATUS) -> Iterator[None]:
    """Turn `errors` raised in the block (directly or inside a DataLoader worker) into `error: <message>` on stderr
    and exit status `code`: the messages name the file, field or setting at fault, a traceback adds nothing."""
    try:
        yield
    except Exception as e:
        message = user_message(e, errors)
        if message is None:
            raise
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(code) from None


def _args(argv: list[str] | None) -> list[str]:
    return sys.argv[1:] if argv is None else argv


def parse_args(argv: list[str] | None = None) -> Config:
    args = _args(argv)
    if any(a in ("-h", "--help") for a in args):
        print("usage: python -m stages.<name> [recipe.yaml ...] [key=value ...]   (keys: see params.yaml; recipes: "
              "configs/)")
        raise SystemExit(0)
    with exit_on():
        return load_config(args)


def explicit_keys(argv: list[str] | None = None) -> set[str]:
    """The settings the command line sets: its overrides' keys and every key its recipes hold."""
    keys = set()
    for item in _args(argv):
        if "=" in item:
            keys.add(item.split("=", 1)[0])
        elif item.endswith(RECIPE_SUFFIXES):
            keys |= set(flat_params(OmegaConf.to_container(OmegaConf.load(item))))
    return keys


def refuse_settings_the_checkpoint_decides(cfg: Config, trained: Config, checkpoint: str,
                                           argv: list[str] | None = None) -> None:
    """A planner loaded from a checkpoint is built from the checkpoint's model and tokens settings: one given on the
    command line (or in a recipe) that differs from the checkpoint's is refused by name, not silently ignored."""
    given, used = flat_params(cfg), flat_params(trained)
    spec_given, spec_used = cfg.model.spec(), trained.model.spec()
    for key in sorted(explicit_keys(argv)):
        section, _, name = key.partition(".")
        if section == "model" and name != "size":
            differs = getattr(spec_given, name, None) != getattr(spec_used, name, None)
            value, was = getattr(spec_given, name, given.get(key)), getattr(spec_used, name, used.get(key))
        elif section in ("model", "tokens"):
            differs, value, was = given.get(key) != used.get(key), given.get(key), used.get(key)
        else:
            continue
        if differs:
            raise ConfigError(f"{key}={value}: {checkpoint} was trained with {key}={was}, and the planner is built "
                              "from the checkpoint's model and tokens settings; drop the setting or use a checkpoint "
                              "trained with it")
