"""Faults around runs and their errors (issue 21): a fresh run never deletes a previous one without being told,
and every user error ends a stage in one line naming the file or setting and what was expected (exit status 2):
settings out of range, a checkpoint that is missing, corrupt, refused or not a planner's, settings the
checkpoint decides, a device the machine lacks, bad data met inside a DataLoader worker."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
import torch

from pipeline.errors import ConfigError, DataError
from pipeline.training.checkpoint import start_fresh
from stages import common
from tests.factories import stage_inputs, training_samples, write_shards


class _Evil:
    def __reduce__(self):
        return (print, ("owned",))


def _one_line_error(capsys, main, args) -> str:
    """The stage's last word on stderr: one `error: ...` line, exit status 2, no traceback of the error (MLflow's
    own log lines may come before it)."""
    with pytest.raises(SystemExit) as stop:
        main(args)
    lines = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in lines if line.startswith("error: ")]
    assert stop.value.code == 2 and len(errors) == 1 and lines[-1] == errors[0], lines[-20:]
    assert not any("pipeline.errors." in line or "DataLoader worker" in line for line in lines), lines[-20:]
    return errors[0]


# --- no silent overwrite -----------------------------------------------------------------------------------------


def test_a_fresh_run_into_a_folder_holding_checkpoints_is_refused_naming_how_to_continue_or_replace(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    previous = [tmp_path / "last.ckpt", tmp_path / "checkpoints" / "step-000100.ckpt"]
    for p in previous:
        p.write_bytes(b"weights")
    with pytest.raises(ConfigError, match=rf"train.out={tmp_path}: holds a previous run's checkpoints \(last.ckpt "
                                          r"and 1 more\); train.resume=last continues that run, "
                                          r"train.overwrite=true replaces it"):
        start_fresh(tmp_path, previous, "train", overwrite=False)
    assert all(p.exists() for p in previous)  # nothing deleted
    start_fresh(tmp_path, previous, "train", overwrite=True)
    assert not any(p.exists() for p in previous)
    start_fresh(tmp_path / "empty", [tmp_path / "empty" / "last.ckpt"], "rl", overwrite=False)  # nothing there: fine


def test_the_sft_and_rl_stages_refuse_to_run_over_a_previous_run(tmp_path, capsys):
    from stages import rl, sft
    from tests.factories import settings

    data = write_shards(tmp_path / "shards", training_samples())
    out = tmp_path / "sft"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "step-000004.ckpt").write_bytes(b"a previous run")
    err = _one_line_error(capsys, sft.main, [*settings(), f"data.out={data}", f"train.out={out}",
                                             "train.num_workers=0", "train.accelerator=cpu", "train.devices=1"])
    assert f"train.out={out}: holds a previous run's checkpoints" in err and "train.overwrite=true" in err
    assert (out / "checkpoints" / "step-000004.ckpt").read_bytes() == b"a previous run"

    _, checkpoint = stage_inputs(tmp_path, 3)
    rl_out = tmp_path / "rl"
    rl_out.mkdir()
    (rl_out / "last.ckpt").write_bytes(b"a previous RL run")
    err = _one_line_error(capsys, rl.main, [f"data.out={data}", f"rl.checkpoint={checkpoint}", f"rl.out={rl_out}",
                                            "decode.top_k=64"])
    assert f"rl.out={rl_out}: holds a previous run's checkpoints (last.ckpt)" in err and "rl.resume=last" in err
    assert (rl_out / "last.ckpt").read_bytes() == b"a previous RL run"


# --- one error style ---------------------------------------------------------------------------------------------


@pytest.fixture
def evaluate_inputs(tmp_path):
    data, checkpoint = stage_inputs(tmp_path, 3)
    return data, checkpoint, [f"data.out={data}", f"eval.out={tmp_path / 'evaluate'}", "eval.sweep=none",
                              "eval.figures=0", "eval.best_of=2", "decode.top_k=64",
                              f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlruns.db'}"]


@pytest.mark.parametrize("make, expected", [
    (lambda p: p.write_text("not a checkpoint\n"), "field 'file': expected a checkpoint written by torch.save"),
    (lambda p: torch.save({"x": _Evil()}, p), "it holds pickled objects, refused: unpickling them could run code"),
    (lambda p: p.write_bytes(pickle.dumps({"a": 1})[:5]), "expected a checkpoint written by torch.save"),
    (lambda p: torch.save({"state_dict": {}}, p), "expected a planner checkpoint written by pipeline.training"),
    (lambda p: None, "no such checkpoint"),
])
def test_a_bad_checkpoint_is_named_in_one_line(evaluate_inputs, tmp_path, capsys, make, expected):
    from stages.evaluate import main

    *_, args = evaluate_inputs
    bad = tmp_path / "bad.ckpt"
    make(bad)
    err = _one_line_error(capsys, main, [*args, f"eval.checkpoint={bad}"])
    assert str(bad) in err and expected in err


@pytest.mark.parametrize("setting, expected", [
    ("eval.max_samples=-5", "eval.max_samples: expected >= 0, got -5"),
    ("tokens.resolution=0", "tokens.resolution: expected a positive bin size in metres, got 0"),
    ("eval.device=cuda:3", "eval.device=cuda:3: this machine has"),
    ("tokens.resolution=0.25", "tokens.resolution=0.25: {checkpoint} was trained with tokens.resolution=0.5"),
    ("model.route_points=16", "model.route_points=16: {checkpoint} was trained with model.route_points=0"),
])
def test_a_bad_or_overridden_setting_is_named_in_one_line(evaluate_inputs, capsys, setting, expected):
    from stages.evaluate import main

    _, checkpoint, args = evaluate_inputs
    err = _one_line_error(capsys, main, [*args, f"eval.checkpoint={checkpoint}", setting])
    assert expected.format(checkpoint=checkpoint) in err


def test_settings_the_checkpoint_agrees_with_are_fine(evaluate_inputs, tmp_path):
    from stages.evaluate import main

    _, checkpoint, args = evaluate_inputs
    main([*args, f"eval.checkpoint={checkpoint}", "tokens.resolution=0.5", "model.d_model=32"])
    assert (tmp_path / "evaluate" / "metrics.json").exists()


def test_bad_data_met_in_a_dataloader_worker_is_unwrapped_to_its_one_line(tmp_path, capsys):
    from stages import sft
    from tests.factories import settings

    samples = training_samples()
    samples[1] = dataclasses.replace(samples[1], cameras=np.zeros((2, 3, 8, 8, 3), np.uint8))  # not 16 x 32
    data = write_shards(tmp_path / "shards", samples)
    err = _one_line_error(capsys, sft.main, [*settings(), f"data.out={data}", f"train.out={tmp_path / 'sft'}",
                                             "train.num_workers=1", "train.batch_size=4", "train.shuffle_buffer=1",
                                             "train.max_steps=4", "train.accelerator=cpu", "train.devices=1",
                                             f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlruns.db'}"])
    assert f"{samples[1].key}: field 'cameras': expected (2, 3, 16, 32, 3) uint8" in err


def test_the_unwrapping_keeps_the_original_line_and_leaves_other_errors_alone():
    wrapped = RuntimeError("Caught DataError in DataLoader worker process 0.\nOriginal Traceback (most recent call "
                           "last):\n  File \"x.py\", line 1, in f\n"
                           "pipeline.errors.DataError: s1: field 'a': expected b\n")
    assert common.user_message(wrapped) == "s1: field 'a': expected b"
    assert common.user_message(DataError("s1", "a", "b")) == "s1: field 'a': expected b"
    assert common.user_message(RuntimeError("Caught ZeroDivisionError in DataLoader worker process 0.\n...")) is None
    assert common.user_message(ValueError("a bug")) is None  # not a user error: its traceback is shown


# --- what held: same seed, same weights; a hard kill loses nothing a resume cannot redo -------------------------


def _sft_args(data, out, *extra):
    from tests.factories import settings

    return [*settings(), f"data.out={data}", f"train.out={out}", "train.batch_size=4", "train.shuffle_buffer=8",
            "train.num_workers=0", "train.accelerator=cpu", "train.devices=1", "train.warmup_steps=2", *extra]


def _weights(path):
    from pipeline.model.checkpoint import read_checkpoint

    return read_checkpoint(path)["state_dict"]


def test_two_fresh_runs_with_the_same_seed_give_identical_weights(tmp_path):
    from pipeline.config import load_config
    from pipeline.training.fit import train_sft

    data = write_shards(tmp_path / "shards", training_samples())
    for name in ("a", "b"):
        train_sft(load_config(_sft_args(data, tmp_path / name, "train.max_steps=4"), path=None), tracking=False)
    a, b = _weights(tmp_path / "a" / "last.ckpt"), _weights(tmp_path / "b" / "last.ckpt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_an_sft_run_killed_with_sigkill_resumes_to_the_weights_of_the_uninterrupted_run(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from pipeline.config import load_config
    from pipeline.training.fit import train_sft
    from tests.conftest import REPO

    data = write_shards(tmp_path / "shards", training_samples())
    steps = ["train.max_steps=60", "train.checkpoint_every=2",
             f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlruns.db'}"]
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "stages.sft", *_sft_args(data, killed, *steps)], cwd=REPO,
                            env={**os.environ, "SDL_VIDEODRIVER": "dummy"}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while not (killed / "checkpoints" / "step-000010.ckpt").exists() and proc.poll() is None:
        assert time.monotonic() < deadline, "the run wrote no checkpoint in time"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    train_sft(load_config(_sft_args(data, killed, *steps, "train.resume=last"), path=None), tracking=False)
    train_sft(load_config(_sft_args(data, tmp_path / "straight", *steps), path=None), tracking=False)
    want, got = _weights(tmp_path / "straight" / "last.ckpt"), _weights(killed / "last.ckpt")
    assert all(torch.equal(want[k], got[k]) for k in want)
