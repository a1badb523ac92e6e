"""MLflow for the stages: which store runs go to, opening it, and a stage's run.

`open_store` runs once per process and store, before a stage's work (start_run and the SFT logger call it too):
- The store's first request gets `tracking.timeout_s` and no retries; MLflow's HTTP client would otherwise retry
  with backoff for about four minutes before failing. A store that does not answer is a ConfigError naming its URI,
  or, with `tracking.required=false`, a warning and the local sqlite store instead.
- Runs carry their host and process id as tags (`process_tags`). A run of the experiment left RUNNING by a process
  of this host that is gone (kill -9, an OOM kill) is set to KILLED.
- A sqlite store is opened under a file lock: two processes creating its tables at once break its migration.
- The experiment is tagged as model development (MLflow's UI otherwise opens it on its GenAI pages).

A stage that DVC runs (DVC sets DVC_STAGE) logs its run as a child of the pipeline's parent run: one per code
state and params.yaml (`pipeline_identity`), found or created by the first stage of a `dvc repro` and shared by
every later one, tagged with the commit, the params' hash and the command; the `report` stage adds the grid's
tables to it and ends it. Each run is tagged with its stage, its DVC stage name (the grid cell) and
tracking.tags (the cell's factors). Metric names follow one scheme everywhere (`metric_names`):
`test/<planner>/<submetric>`, `train/<term>`, `rl/<quantity>`, `data/<quantity>`, `export/<quantity>`.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import logging
import os
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

from pipeline.config import Config, TrackingConfig, flat_params
from pipeline.errors import ConfigError
from pipeline.provenance import PIPELINE_FILES, git

REPO_ROOT = Path(__file__).resolve().parent.parent
HOST_TAG, PID_TAG = "process.host", "process.pid"
PIPELINE_TAG, CELL_TAG, PARENT_TAG = "pipeline.id", "cell", "mlflow.parentRunId"
STAGE_ENV = "DVC_STAGE"  # DVC sets it for each stage command it runs (stage@item for a matrix cell)
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}

log = logging.getLogger(__name__)

# (configured URI, experiment, required, timeout) -> the URI this process's runs go to
_opened: dict[tuple[str, str, bool, int], str] = {}


def local_store_uri() -> str:
    return f"sqlite:///{REPO_ROOT / 'mlruns.db'}"


def artifact_location(uri: str) -> str:
    """Where a new experiment of the store `uri` keeps its artifacts: `mlartifacts/` beside a sqlite store's file
    (for the default store, the repo's), else the repo's."""
    database = _sqlite_file(uri)
    return ((Path(os.path.realpath(database)).parent if database else REPO_ROOT) / "mlartifacts").as_uri()


def process_tags() -> dict[str, str]:
    """Which process a run belongs to: what `open_store` reads to tell a dead run from a live one."""
    return {HOST_TAG: socket.gethostname(), PID_TAG: str(os.getpid())}


def open_store(cfg: Config) -> str:
    """Check the configured store answers (else fall back or raise), create the experiment, close the runs of dead
    processes; -> the URI runs go to. Stages call it before any work; later calls return the first answer."""
    t = cfg.tracking
    uri, label = _configured(cfg)
    key = (uri, t.experiment, t.required, t.timeout_s)
    if key not in _opened:
        local = local_store_uri()
        try:
            experiment_id = _open(uri, label, t)
        except ConfigError as err:
            if uri == local:
                raise
            if t.required:
                raise ConfigError(f"{err}; tracking.required=false logs to {local} instead") from None
            log.warning("%s; tracking.required=false, so this run logs to %s instead", err, local)
            uri, experiment_id = local, _open(local, f"the local store {local}", t)
        _kill_runs_of_dead_processes(uri, experiment_id)
        _opened[key] = uri
    return _opened[key]


@contextlib.contextmanager
def start_run(cfg: Config, stage: str, tags: dict | None = None) -> Iterator[object]:
    """Open an MLflow run named after the stage, with every config value logged as a param."""
    uri = open_store(cfg)
    import mlflow

    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment(cfg.tracking.experiment)
    with mlflow.start_run(run_name=run_name(stage), tags={**run_tags(cfg, uri, stage), **(tags or {})}) as run:
        params = flat_params(cfg)
        for i in range(0, len(params), 100):  # MLflow takes at most 100 params per batch
            mlflow.log_params(dict(list(params.items())[i : i + 100]))
        yield run


def run_name(stage: str) -> str:
    """A run's name: its DVC stage (the grid cell, `sft@dlm-0`) when DVC runs it, else the stage's."""
    return os.environ.get(STAGE_ENV) or stage


def run_tags(cfg: Config, uri: str, stage: str) -> dict[str, str]:
    """A stage's run tags: stage, process, tracking.tags, and under DVC its cell and pipeline parent."""
    tags = {"stage": stage, **process_tags(), **{str(k): str(v) for k, v in cfg.tracking.tags.items()}}
    cell = os.environ.get(STAGE_ENV)
    if cell:
        identity = pipeline_identity()
        tags.update({CELL_TAG: cell, PIPELINE_TAG: identity[PIPELINE_TAG],
                     PARENT_TAG: pipeline_parent(uri, cfg.tracking.experiment, identity)})
    return tags


def metric_names(values: dict, prefix: str) -> dict[str, float]:
    """Nested results (method -> metric -> value, counts, intervals) as MLflow metrics named
    `prefix/a/b/...`; values that are not numbers (a data hash, a path) are left out."""
    out: dict[str, float] = {}
    for key, value in values.items():
        name = f"{prefix}/{key}"
        if isinstance(value, dict):
            out.update(metric_names(value, name))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[name] = float(value)
    return out


def pipeline_identity() -> dict[str, str]:
    """What makes one pipeline invocation: the commit, a hash of the uncommitted changes to the code and recipes
    (PIPELINE_FILES), the params.yaml content and the DVC experiment's name, if any; `pipeline.id` is a hash of
    all of them."""
    try:
        commit, diff = git("rev-parse", "HEAD").strip(), git("diff", "HEAD", "--binary", "--", *PIPELINE_FILES)
    except (OSError, subprocess.SubprocessError):
        commit, diff = "unknown (not a git checkout)", ""
    params = (REPO_ROOT / "params.yaml").read_bytes() if (REPO_ROOT / "params.yaml").is_file() else b""
    experiment = os.environ.get("DVC_EXP_NAME", "")
    parts = {"pipeline.commit": commit, "pipeline.uncommitted": hashlib.sha256(diff.encode()).hexdigest()[:16]
             if diff else "none", "pipeline.params_sha": hashlib.sha256(params).hexdigest()[:16],
             "pipeline.dvc_experiment": experiment or "none"}
    parts[PIPELINE_TAG] = hashlib.sha256(repr(sorted(parts.items())).encode()).hexdigest()[:16]
    return parts


def pipeline_parent(uri: str, experiment: str, identity: dict[str, str]) -> str:
    """The id of the pipeline's parent run in `experiment`: found by its pipeline.id tag, or created (RUNNING,
    until the report stage ends it) with the identity as tags and params.yaml as an artifact."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    experiment_id = client.get_experiment_by_name(experiment).experiment_id
    query = f"tags.`{PIPELINE_TAG}` = '{identity[PIPELINE_TAG]}' and tags.stage = 'pipeline'"
    with _file_lock(f"{uri}|{experiment}|{identity[PIPELINE_TAG]}"):  # cells starting at once make one parent
        found = client.search_runs([experiment_id], query, max_results=1)
        if found:
            return found[0].info.run_id
        command = "dvc exp run" if identity["pipeline.dvc_experiment"] != "none" else "dvc repro"
        run = client.create_run(experiment_id, run_name=f"pipeline {identity['pipeline.commit'][:8]}",
                                tags={**identity, "stage": "pipeline", "pipeline.command": command})
        if (REPO_ROOT / "params.yaml").is_file():
            client.log_artifact(run.info.run_id, str(REPO_ROOT / "params.yaml"))
        return run.info.run_id


def _configured(cfg: Config) -> tuple[str, str]:
    """The store's URI, and it as messages name it: with the setting it came from."""
    if uri := cfg.tracking.tracking_uri:
        return uri, f"tracking.tracking_uri={uri}"
    if uri := os.environ.get("MLFLOW_TRACKING_URI"):
        return uri, f"MLFLOW_TRACKING_URI={uri}"
    return local_store_uri(), f"the local store {local_store_uri()}"


def _open(uri: str, label: str, t: TrackingConfig) -> str:
    """The store's first requests, each on one try within t.timeout_s: find or create the experiment; -> its id."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    from mlflow.tracking import MlflowClient

    try:
        with _sqlite_lock(uri), _one_try(t.timeout_s):
            client = MlflowClient(uri)  # a sqlite store creates or migrates its tables here
            found = client.get_experiment_by_name(t.experiment)
            if found is None:
                return client.create_experiment(t.experiment, artifact_location=artifact_location(uri),
                                                tags=EXPERIMENT_KIND)
            for key, value in EXPERIMENT_KIND.items():
                if found.tags.get(key) != value:  # an experiment made before the tag
                    client.set_experiment_tag(found.experiment_id, key, value)
            return found.experiment_id
    except Exception as err:  # refused, timed out, an HTTP error, an unreadable file: all are "cannot log here"
        raise ConfigError(f"{label}: the MLflow store does not answer ({_root_cause(err)}; one try within "
                          f"tracking.timeout_s={t.timeout_s})") from None


@contextlib.contextmanager
def _one_try(timeout_s: int) -> Iterator[None]:
    """MLflow's HTTP client reads its retry count and timeout from the environment at each request."""
    wanted = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": str(timeout_s)}
    saved = {name: os.environ.get(name) for name in wanted}
    os.environ.update(wanted)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextlib.contextmanager
def _file_lock(name: str) -> Iterator[None]:
    """An exclusive lock among this host's processes, one per `name`. Kept in the temp dir, so it leaves no file
    in the repo."""
    digest = hashlib.sha256(name.encode()).hexdigest()[:16]
    with open(Path(tempfile.gettempdir()) / f"reflectdrive2-mlflow-{digest}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


@contextlib.contextmanager
def _sqlite_lock(uri: str) -> Iterator[None]:
    """An exclusive lock per sqlite file, held while the store is first opened (tables created or migrated, the
    experiment created)."""
    database = _sqlite_file(uri)
    if not database:  # not sqlite, or an in-memory database: nothing shared to guard
        yield
        return
    with _file_lock(os.path.realpath(database)):
        yield


def _sqlite_file(uri: str) -> str | None:
    """The database file of a sqlite store's URI; None for other stores and in-memory databases."""
    from sqlalchemy.engine import make_url

    if not uri.startswith("sqlite:"):
        return None
    return make_url(uri).database or None


def _kill_runs_of_dead_processes(uri: str, experiment_id: str) -> None:
    from mlflow.tracking import MlflowClient

    client, host = MlflowClient(uri), socket.gethostname()
    running, token = [], None
    while True:
        page = client.search_runs([experiment_id], "attributes.status = 'RUNNING'", max_results=1000,
                                  page_token=token)
        running.extend(page)
        token = page.token
        if not token:
            break
    for run in running:
        tags = run.data.tags
        pid = tags.get(PID_TAG, "")
        if tags.get(HOST_TAG) == host and pid.isdigit() and not _alive(int(pid)):
            client.set_terminated(run.info.run_id, "KILLED")  # end time: now
            log.warning("MLflow run %s (%s) was left RUNNING by process %s on %s, which is gone: marked KILLED",
                        run.info.run_id, run.info.run_name, pid, host)


def _alive(pid: int) -> bool:
    """Whether a process `pid` exists here. A dead run's pid taken by a new process reads as alive: that run stays
    RUNNING until the new process is gone too."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _root_cause(err: BaseException) -> str:
    """The innermost error of a chain (e.g. "[Errno 111] Connection refused" under MLflow's and requests' wrappers),
    on one line."""
    seen = {id(err)}
    while (inner := err.__cause__ or err.__context__) is not None and id(inner) not in seen:
        err = inner
        seen.add(id(err))
    text = " ".join(str(err).split())
    return (text[:200] + "...") if len(text) > 200 else (text or type(err).__name__)
