"""Nothing lost, nothing leaked: an MLflow store that does not answer stops a stage at once (or, when allowed, gives
way to the local store), runs of killed processes do not stay RUNNING, two writers share one sqlite store, a local
Ray instance wants its token and goes down with its driver on every exit Python sees."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.errors import ConfigError
from pipeline.ray_runtime import isolated_ray_env
from pipeline.tracking import HOST_TAG, PID_TAG, open_store, process_tags, start_run
from pipeline.training.mlflow_run import sft_logger

REPO = Path(__file__).resolve().parent.parent


def tracking(uri: str, *overrides: str):
    return load_config([f"tracking.tracking_uri={uri}", "tracking.experiment=faults", *overrides], path=None)


def sqlite_uri(folder: Path) -> str:
    return f"sqlite:///{folder / 'mlruns.db'}"


def closed_port() -> int:
    """A port nothing listens on: bound, then released."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- a store that does not answer -------------------------------------------------------------------------------


@pytest.mark.parametrize("where", ["setting", "environment"])
def test_an_unreachable_server_fails_the_check_within_seconds_in_one_line_naming_the_uri(where, monkeypatch):
    uri = f"http://127.0.0.1:{closed_port()}"
    if where == "setting":
        cfg, named = tracking(uri), f"tracking.tracking_uri={uri}"
    else:
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
        cfg, named = load_config(["tracking.experiment=faults"], path=None), f"MLFLOW_TRACKING_URI={uri}"
    start = time.monotonic()
    with pytest.raises(ConfigError) as err:
        open_store(cfg)
    assert time.monotonic() - start < 5
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"{named}: the MLflow store does not answer (")
    assert "Connection refused" in message and "tracking.required=false" in message


def test_a_server_that_accepts_but_never_answers_fails_after_the_timeout_without_retries():
    with socket.socket() as silent:  # the kernel completes the handshake; nobody ever reads or replies
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        uri = f"http://127.0.0.1:{silent.getsockname()[1]}"
        start = time.monotonic()
        with pytest.raises(ConfigError, match="does not answer .*timed out.*tracking.timeout_s=1"):
            open_store(tracking(uri, "tracking.timeout_s=1"))
        assert 1 <= time.monotonic() - start < 4  # one try of 1 s, not MLflow's 7 retries with backoff


def test_a_stage_run_and_the_sft_logger_stop_at_an_unreachable_store_before_logging():
    cfg = tracking(f"http://127.0.0.1:{closed_port()}")
    start = time.monotonic()
    with pytest.raises(ConfigError, match="does not answer"):
        with start_run(cfg, "prepare"):
            pytest.fail("the run opened")
    with pytest.raises(ConfigError, match="does not answer"):
        sft_logger(cfg)
    assert time.monotonic() - start < 8


def test_with_required_false_an_unreachable_store_gives_way_to_the_local_store_and_says_so(tmp_path, monkeypatch,
                                                                                          caplog):
    import mlflow

    import pipeline.tracking

    monkeypatch.setattr(pipeline.tracking, "REPO_ROOT", tmp_path)  # the local store: tmp_path/mlruns.db
    unreachable = f"http://127.0.0.1:{closed_port()}"
    cfg = tracking(unreachable, "tracking.required=false")
    with caplog.at_level(logging.WARNING, logger="pipeline.tracking"):
        assert open_store(cfg) == sqlite_uri(tmp_path)
    (warning,) = [r.getMessage() for r in caplog.records]
    assert unreachable in warning and sqlite_uri(tmp_path) in warning and "logs to" in warning
    with start_run(cfg, "prepare") as run:
        mlflow.log_metric("samples", 3)
    assert mlflow.MlflowClient(sqlite_uri(tmp_path)).get_run(run.info.run_id).data.metrics == {"samples": 3}


def test_a_check_timeout_under_one_second_is_refused_naming_the_setting():
    with pytest.raises(ConfigError, match=r"^tracking.timeout_s: expected >= 1, got 0$"):
        load_config(["tracking.timeout_s=0"], path=None)


def test_a_sqlite_store_in_a_tmp_dir_passes_the_check_and_gets_the_experiment_with_artifacts_beside_it(
        tmp_path):
    from mlflow.tracking import MlflowClient

    uri = sqlite_uri(tmp_path)
    assert open_store(tracking(uri)) == uri
    experiment = MlflowClient(uri).get_experiment_by_name("faults")
    assert experiment.artifact_location == (tmp_path / "mlartifacts").as_uri()  # beside the store, not in the repo


# --- runs of processes that are gone ----------------------------------------------------------------------------


def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()  # reaped: the pid names no process now
    return child.pid


def test_a_run_left_running_by_a_dead_process_of_this_host_is_marked_killed_when_a_stage_opens_the_store(tmp_path):
    from mlflow.tracking import MlflowClient

    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri)
    experiment = client.create_experiment("faults", artifact_location=(tmp_path / "artifacts").as_uri())
    host = socket.gethostname()
    runs = {name: client.create_run(experiment, tags=tags, run_name=name).info.run_id for name, tags in {
        "dead": {HOST_TAG: host, PID_TAG: str(dead_pid())},
        "alive": {HOST_TAG: host, PID_TAG: str(os.getpid())},
        "other host": {HOST_TAG: f"not-{host}", PID_TAG: str(dead_pid())},
        "untagged": {},
    }.items()}

    open_store(tracking(uri))

    status = {name: client.get_run(run_id).info for name, run_id in runs.items()}
    assert status["dead"].status == "KILLED" and status["dead"].end_time is not None
    assert {name: info.status for name, info in status.items() if name != "dead"} == dict.fromkeys(
        ("alive", "other host", "untagged"), "RUNNING")


def test_stage_runs_and_sft_runs_carry_this_host_and_process_id(tmp_path):
    cfg = tracking(sqlite_uri(tmp_path))
    with start_run(cfg, "evaluate") as run:
        stage_tags = run.data.tags
    logger = sft_logger(cfg)
    sft_tags = logger.experiment.get_run(logger.run_id).data.tags
    mine = {HOST_TAG: socket.gethostname(), PID_TAG: str(os.getpid())}
    assert process_tags() == mine
    assert mine.items() <= stage_tags.items() and mine.items() <= sft_tags.items()


def test_a_resumed_sft_run_marked_killed_is_running_again_under_this_process(tmp_path):
    from mlflow.tracking import MlflowClient

    cfg = tracking(sqlite_uri(tmp_path))
    client = MlflowClient(sqlite_uri(tmp_path))
    open_store(cfg)
    experiment = client.get_experiment_by_name("faults").experiment_id
    old = client.create_run(experiment, tags={HOST_TAG: socket.gethostname(), PID_TAG: str(dead_pid())}).info.run_id
    client.set_terminated(old, "KILLED")
    logger = sft_logger(cfg, resume_run_id=old)
    assert logger.run_id == old
    run = client.get_run(old)
    assert run.info.status == "RUNNING" and run.data.tags[PID_TAG] == str(os.getpid())


# --- two writers, one sqlite store ------------------------------------------------------------------------------

WRITER = '''
import sys, time
from pathlib import Path
import mlflow
from pipeline.config import load_config
from pipeline.tracking import start_run
uri, name, go = sys.argv[1:]
Path(f"{go}.{name}").touch()  # imported: waiting for the other writer, to open the new store at the same moment
while not Path(go).exists():
    time.sleep(0.01)
with start_run(load_config([f"tracking.tracking_uri={uri}", "tracking.experiment=faults"], path=None), name):
    for step in range(20):
        mlflow.log_metric("step", step, step=step)
'''


def test_two_processes_logging_to_one_new_sqlite_store_at_once_both_succeed(tmp_path):
    from mlflow.tracking import MlflowClient

    uri, go = sqlite_uri(tmp_path), tmp_path / "go"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    writers = [subprocess.Popen([sys.executable, str(script), uri, name, str(go)], cwd=tmp_path, env=env,
                                stderr=subprocess.PIPE, text=True) for name in ("first", "second")]
    deadline = time.monotonic() + 60
    while not all(Path(f"{go}.{name}").exists() for name in ("first", "second")) and time.monotonic() < deadline:
        time.sleep(0.05)
    go.touch()
    errors = [w.communicate(timeout=120)[1] for w in writers]
    assert [w.returncode for w in writers] == [0, 0], "\n".join(e[-2000:] for e in errors)
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("faults").experiment_id])
    assert sorted(r.info.run_name for r in runs) == ["first", "second"]
    assert all(r.info.status == "FINISHED" and len(client.get_metric_history(r.info.run_id, "step")) == 20
               for r in runs)


# --- Ray --------------------------------------------------------------------------------------------------------


def test_a_local_ray_from_connect_refuses_http_requests_without_its_token(local_ray):
    import ray

    node = ray.nodes()[0]
    token = Path(os.environ["RAY_AUTH_TOKEN_PATH"]).read_text().strip()
    # The dashboard agent's HTTP API (jobs on this node) and the metrics exporter; connect() starts no dashboard.
    for url in (f"http://127.0.0.1:{node['DashboardAgentListenPort']}/api/job_agent/jobs/",
                f"http://127.0.0.1:{node['MetricsExportPort']}/metrics"):
        assert http_status(url) == 401, url
        assert http_status(url, {"Authorization": f"Bearer {token}"}) != 401, url


def http_status(url: str, headers: dict | None = None) -> int:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=10) as response:
            return response.status
    except urllib.error.HTTPError as err:
        return err.code


# The driver joins Ray the way the RL stage does (a RewardPool calls connect()), then is stopped while a reward
# call is in flight, or fails.
DRIVER = '''
import sys, time
import numpy as np
from pipeline.config import load_config
from pipeline.pdms.synthetic import busy_road
from pipeline.rl.rewards import RewardPool

class Slow:
    def score(self, sample, trajectories):
        time.sleep(300)

pool = RewardPool(load_config(["rl.reward_workers=1"], path=None), Slow)
if sys.argv[1] == "fails":
    raise RuntimeError("the driver fails")
scene = busy_road(0)
print("SCORING", flush=True)
pool.score([(scene, scene.expert[None])])
'''


def session_processes(session: Path) -> dict[int, str]:
    """Processes whose command line or open files name the session dir (pid -> command line). Ray's agents and
    workers rename themselves (ray::DashboardAgent, ray::IDLE), so their command lines alone do not show it."""
    found = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            command = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            files = [os.readlink(fd) for fd in (proc / "fd").iterdir()]
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if str(session) in command or any(f.startswith(str(session)) for f in files):
            found[int(proc.name)] = command
    return found


@pytest.mark.slow
@pytest.mark.parametrize("stop, status", [("SIGTERM", -signal.SIGTERM), ("SIGINT", -signal.SIGINT), ("fails", 1)])
def test_a_driver_stopped_by_a_signal_or_failing_leaves_no_ray_process_of_its_session(stop, status, short_tmp_dir):
    root = short_tmp_dir / stop.lower()
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(isolated_ray_env(root), PYTHONPATH=str(REPO))
    script, errors = root / "driver.py", root / "driver.err"
    script.write_text(textwrap.dedent(DRIVER))
    with open(errors, "w") as stderr:
        driver = subprocess.Popen([sys.executable, str(script), "fails" if stop == "fails" else "runs"], env=env,
                                  cwd=REPO, stdout=subprocess.PIPE, stderr=stderr, text=True)
    try:
        if stop != "fails":
            assert driver.stdout.readline().strip() == "SCORING", errors.read_text()[-3000:]
            time.sleep(1)  # the reward call is in flight
            driver.send_signal(getattr(signal, stop))
        driver.wait(timeout=120)
    finally:
        driver.kill()
    (session,) = (root / "ray").glob(f"session_*_{driver.pid}")  # Ray names the session after its driver's pid
    deadline = time.monotonic() + 15
    while (left := session_processes(session)) and time.monotonic() < deadline:
        time.sleep(0.5)
    try:
        assert driver.returncode == status, errors.read_text()[-3000:]
        assert not left, left
    finally:
        for pid in left:  # the machine stays clean when an assertion fails
            os.kill(pid, signal.SIGKILL)


def test_a_process_forked_from_the_ray_driver_ends_on_sigterm_without_waiting_on_ray(local_ray):
    """A process pool forked from the driver (prepare's, in the same process as an RL run's Ray) inherits the
    driver's stop-signal handler but not its Ray connection: terminating the pool must not hang its workers."""
    import multiprocessing
    import signal
    import time

    child = multiprocessing.get_context("fork").Process(target=time.sleep, args=(60,))
    child.start()
    time.sleep(0.5)
    child.terminate()
    child.join(15)
    assert child.exitcode == -signal.SIGTERM
