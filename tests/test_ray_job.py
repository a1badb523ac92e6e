"""The cluster side of RL: `ray job submit` against a local head started here, the cluster-launcher config,
and the entry point that `ray submit` / `ray job submit` run.

The head runs on free ports with its temp files and auth token under tmp_path, and is stopped by its own process
group id (`ray stop` would stop every Ray instance on the machine, other people's included).
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import types
import urllib.request
from pathlib import Path

import pytest
import yaml

import cluster.rl_entry as rl_entry
from pipeline.ray_runtime import isolated_ray_env

REPO = Path(__file__).resolve().parent.parent
RAY = Path(sys.executable).parent / "ray"
HEAD_PORTS = ("port", "dashboard-port", "ray-client-server-port", "dashboard-agent-listen-port",
              "dashboard-agent-grpc-port", "runtime-env-agent-port", "metrics-export-port", "node-manager-port",
              "object-manager-port")

# Scene i has i + 1 candidates whose final x is 10 i + j (j = candidate); the job's scorer returns that x, so
# the expected rewards are known by hand. It runs as the job's __main__, so the actors get its classes by value.
# It scores twice: joining through RAY_ADDRESS (as `ray job submit` sets it), then through rl.ray_address.
JOB_SCRIPT = '''
import json, os
import numpy as np
import ray
import pipeline
from pipeline.config import load_config
from pipeline.rl.rewards import RewardPool
from pipeline.scene import Agents, MapData, Sample

class FinalX:
    def score(self, sample, trajectories):
        return {"pdms": trajectories[:, -1, 0].astype(float), "pid": np.full(len(trajectories), os.getpid())}

def scene(i):
    return Sample(np.zeros((4, 7), np.float32), 1, "go straight", np.zeros((8, 3), np.float32), Agents.empty(),
                  MapData([], [], np.zeros((0, 2), np.float32), []), None,
                  {"source": "job", "log": str(i), "ego_id": "ego", "t0": 0.0})

def run(overrides):
    with RewardPool(load_config(["rl.reward_workers=2", *overrides]), FinalX) as pool:
        results = pool.score(batch)
        gcs = ray.get_runtime_context().gcs_address
    return {"pdms": [r["pdms"].tolist() for r in results], "actors": len({int(r["pid"][0]) for r in results}),
            "gcs": gcs, "ray_left_running": ray.is_initialized()}

batch = []
for i in range(4):
    candidates = np.zeros((i + 1, 8, 3))
    candidates[:, -1, 0] = 10 * i + np.arange(i + 1)
    batch.append((scene(i), candidates))
address = os.environ["RAY_ADDRESS"]
runs = {"env": run([])}
del os.environ["RAY_ADDRESS"]
runs["config"] = run([f"rl.ray_address={address}"])
print("REWARDS " + json.dumps({"address": address, "runs": runs, "pipeline": pipeline.__file__}))
'''


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_dashboard(url: str, token: str, head: subprocess.Popen, log: Path, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    request = urllib.request.Request(f"{url}/api/version", headers={"Authorization": f"Bearer {token}"})
    while time.monotonic() < deadline:
        if head.poll() is not None:
            pytest.fail(f"ray start exited with {head.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(request, timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    pytest.fail(f"the Ray dashboard at {url} did not answer within {timeout_s} s:\n{log.read_text()[-3000:]}")


def _stop(head: subprocess.Popen) -> None:
    """SIGTERM to `ray start --block` drains the node and ends its processes; whatever of its process group is
    still there after a grace period gets SIGKILL."""
    if head.poll() is None:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(timeout=45)
        except subprocess.TimeoutExpired:
            pass
    deadline = time.monotonic() + 20
    while _group_alive(head.pid) and time.monotonic() < deadline:
        time.sleep(0.25)
    if _group_alive(head.pid):
        os.killpg(head.pid, signal.SIGKILL)
    head.wait()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


@pytest.fixture
def ray_head(short_tmp_dir):
    """A head node on 127.0.0.1: yields (dashboard url, GCS port, env for the Ray CLI)."""
    root = short_tmp_dir / "head"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(isolated_ray_env(root))
    env["PATH"] = f"{RAY.parent}{os.pathsep}{env['PATH']}"  # the job's `python` is the head's PATH's python
    ports = {name: _free_port() for name in HEAD_PORTS}
    log = root / "head.log"
    command = [str(RAY), "start", "--head", "--block", "--node-ip-address=127.0.0.1", "--dashboard-host=127.0.0.1",
               "--num-cpus=2", "--disable-usage-stats", *(f"--{k}={v}" for k, v in ports.items())]
    with open(log, "w") as out:
        head = subprocess.Popen(command, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        url = f"http://127.0.0.1:{ports['dashboard-port']}"
        _wait_for_dashboard(url, Path(env["RAY_AUTH_TOKEN_PATH"]).read_text().strip(), head, log)
        yield url, ports["port"], env
    finally:
        _stop(head)


def test_ray_job_submit_scores_a_batch_through_reward_workers_on_the_head(ray_head, tmp_path):
    url, gcs_port, env = ray_head
    script = tmp_path / "reward_job.py"
    script.write_text(JOB_SCRIPT)
    submit = subprocess.run(
        [str(RAY), "job", "submit", "--address", url, "--working-dir", str(REPO), "--", "python", str(script)],
        env=env, capture_output=True, text=True, timeout=240,
    )
    output = submit.stdout + submit.stderr
    assert submit.returncode == 0, output[-4000:]
    job_id = re.search(r"Job '(raysubmit_\w+)' succeeded", output).group(1)

    logs = subprocess.run([str(RAY), "job", "logs", "--address", url, job_id], env=env, capture_output=True,
                          text=True, timeout=60)
    assert logs.returncode == 0, logs.stderr[-2000:]
    report = json.loads(re.search(r"^REWARDS (.*)$", logs.stdout, re.M).group(1))
    assert report["address"].endswith(f":{gcs_port}")  # what `ray job submit` gave the driver: this head
    for how, run in report["runs"].items():
        assert run["pdms"] == [[10.0 * i + j for j in range(i + 1)] for i in range(4)], how
        assert run["actors"] == 2, how
        assert run["gcs"] == report["address"], how  # joined this head, both ways
        assert not run["ray_left_running"], how  # the pool connected, so closing it disconnected
    assert "working_dir_files" in report["pipeline"]  # the job imported the project from the uploaded copy


def _uncommented_cloud_example(text: str) -> dict:
    """The commented-out AWS block at the end of rl.yaml, as YAML."""
    block = text[text.index("# provider:", text.index("# ---- cloud provider example")):]
    return yaml.safe_load("\n".join(line[2:] for line in block.splitlines()))


def test_cluster_yaml_passes_the_ray_launcher_schema_local_and_cloud_example():
    from ray.autoscaler._private.util import prepare_config, validate_config  # what `ray up` runs first

    text = (REPO / "cluster" / "rl.yaml").read_text()
    config = yaml.safe_load(text)
    assert config["provider"] == {"type": "local", "head_ip": "127.0.0.1", "worker_ips": []}
    assert config["auth_mode"] == "token"
    assert config["file_mounts"] == {"~/reflectdrive2": "."}
    assert any("make env" in c for c in config["setup_commands"])
    assert any("ray start --head" in c for c in config["head_start_ray_commands"])
    assert any("ray start --address=$RAY_HEAD_IP:6379" in c for c in config["worker_start_ray_commands"])
    validate_config(prepare_config(config))

    cloud = _uncommented_cloud_example(text)
    assert cloud["provider"]["type"] == "aws" and cloud["head_node_type"] in cloud["available_node_types"]
    on_aws = {k: v for k, v in config.items() if k not in ("provider", "auth")} | cloud
    validate_config(prepare_config(on_aws))


def test_rl_entry_runs_train_main_from_the_project_root(monkeypatch, tmp_path):
    calls = []
    fake = types.ModuleType("stages.rl")
    fake.main = lambda argv: calls.append((list(argv), Path.cwd())) or 0
    monkeypatch.setitem(sys.modules, "stages.rl", fake)
    monkeypatch.setattr(os, "execv", lambda *a: pytest.fail(f"re-executed although the venv runs: {a}"))
    monkeypatch.setattr(sys, "prefix", str(REPO / ".venv"))
    monkeypatch.chdir(tmp_path)
    assert rl_entry.main(["rl.steps=2", "rl.reward_workers=3"]) == 0
    assert calls == [(["rl.steps=2", "rl.reward_workers=3"], REPO)]


def test_rl_entry_reexecs_into_the_project_venv_from_another_python(monkeypatch, tmp_path):
    project = tmp_path / "reflectdrive2"
    (project / ".venv" / "bin").mkdir(parents=True)
    (project / ".venv" / "bin" / "python").write_text("")
    execs = []
    monkeypatch.setattr(os, "execv", lambda path, args: execs.append((path, args)))
    monkeypatch.setattr(sys, "argv", ["rl_entry.py", "rl.steps=1"])
    monkeypatch.setattr(sys, "prefix", "/usr")
    rl_entry._reexec_in_project_venv(project)
    python = str(project / ".venv" / "bin" / "python")
    assert execs == [(python, [python, str(Path(rl_entry.__file__).resolve()), "rl.steps=1"])]

    execs.clear()
    monkeypatch.setattr(sys, "prefix", str(project / ".venv"))
    rl_entry._reexec_in_project_venv(project)
    assert execs == []


def test_rl_entry_outside_a_checkout_uses_reflectdrive_home(monkeypatch, tmp_path):
    monkeypatch.setattr(rl_entry, "__file__", str(tmp_path / "rl_entry.py"))  # as `ray submit` copies it to ~
    monkeypatch.setenv("REFLECTDRIVE_HOME", str(tmp_path / "elsewhere"))
    assert rl_entry.project_root() == (tmp_path / "elsewhere").resolve()
    with pytest.raises(SystemExit, match="no project at .*elsewhere.*REFLECTDRIVE_HOME"):
        rl_entry.main([])
