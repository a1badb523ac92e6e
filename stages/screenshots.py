"""Not a DVC stage: what the MLflow UI shows of the pipeline's runs, as a browser renders it.

    python -m stages.screenshots [out=docs] [store=sqlite:///mlruns.db] [experiment=reflectdrive2]

Starts `mlflow server` on a free port of 127.0.0.1 on the store, loads in headless Chromium (Debian's `chromium`
package) the runs table of the latest pipeline run's cells (of those that evaluated cells) and the compare view of
its evaluation cells, and saves
`mlflow_runs.png` and `mlflow_compare.png` under `out`. Everything it starts, it stops.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

from pipeline.tracking import PARENT_TAG, local_store_uri
from stages.common import exit_on

OPTIONS = {"out": "docs", "store": "", "experiment": "reflectdrive2"}
CHROMIUM = ("chromium", "chromium-browser", "google-chrome")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(url: str, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"{url}: the MLflow server did not answer within {seconds:.0f} s")


def _browser() -> str:
    for name in CHROMIUM:
        if path := shutil.which(name):
            return path
    raise FileNotFoundError("no Chromium found (looked for " + ", ".join(CHROMIUM) + "); on Debian: "
                            "apt-get install chromium")


def screenshot(browser: str, url: str, path: Path, profile: Path, size: str = "1600,1000") -> None:
    """One page as Chromium renders it after its scripts have run (a virtual-time budget lets the UI fetch)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([browser, "--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    f"--user-data-dir={profile}", f"--window-size={size}", "--virtual-time-budget=20000",
                    f"--screenshot={path}", url], check=True, capture_output=True, timeout=120)
    if not path.is_file() or path.stat().st_size == 0:
        raise RuntimeError(f"{path}: Chromium wrote no screenshot of {url}")


def pages(store: str, experiment: str, base: str) -> dict[str, str]:
    """File name -> URL: the experiment's runs table, and the compare view of the latest parent's children."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(store)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        raise FileNotFoundError(f"{store}: no experiment {experiment!r}; run `make repro` first")
    parents = client.search_runs([found.experiment_id], "tags.stage = 'pipeline'", max_results=50,
                                 order_by=["attributes.start_time DESC"])
    for parent in parents:  # the latest pipeline run that evaluated grid cells (a rerun of one stage has none)
        cells = f"tags.`{PARENT_TAG}` = '{parent.info.run_id}'"
        evaluated = client.search_runs([found.experiment_id], f"{cells} and tags.cell LIKE 'evaluate_%'",
                                       max_results=50)
        if evaluated:
            break
    else:
        raise FileNotFoundError(f"{store}: no pipeline run with evaluated cells in {experiment!r}; run `make repro`")
    compare = urllib.parse.urlencode({"runs": json.dumps([r.info.run_id for r in evaluated]),
                                      "experiments": json.dumps([found.experiment_id])})
    # workflowType=machine_learning: MLflow 3.18's UI opens every experiment on its GenAI pages unless the page
    # asks for the model-training view (the toggle at its top left, remembered by the browser)
    view = {"workflowType": "machine_learning"}
    table = urllib.parse.urlencode({**view, "searchFilter": cells, "orderByKey": "metrics.`test/draft/pdms`",
                                    "orderByAsc": "false"})
    return {"mlflow_runs.png": f"{base}/#/experiments/{found.experiment_id}/runs?{table}",
            "mlflow_compare.png": f"{base}/#/compare-runs?{compare}&{urllib.parse.urlencode(view)}"}


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    options = dict(OPTIONS)
    for arg in args:
        key, _, value = arg.partition("=")
        if key not in options or not value:
            raise SystemExit(f"usage: python -m stages.screenshots [out=docs] [store=URI] [experiment=NAME]\n"
                             f"unknown or empty option {arg!r}")
        options[key] = value
    store = options["store"] or local_store_uri()
    with exit_on((FileNotFoundError, TimeoutError, RuntimeError), 2):
        browser = _browser()
        port = _free_port()
        base = f"http://127.0.0.1:{port}"
        mlflow = Path(sys.executable).parent / "mlflow"
        env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true"}
        server = subprocess.Popen([str(mlflow), "server", "--backend-store-uri", store, "--host", "127.0.0.1",
                                   "--port", str(port), "--workers", "1"], env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            _wait_for(f"{base}/health", 90)
            with tempfile.TemporaryDirectory(prefix="rd2-chromium-") as profile:
                for name, url in pages(store, options["experiment"], base).items():
                    size = "1600,2200" if "compare" in name else "1800,1000"  # the compare page is long
                    screenshot(browser, url, Path(options["out"]) / name, Path(profile), size)
                    print(f"{Path(options['out']) / name}: {url}", file=sys.stderr)
        finally:
            os.killpg(server.pid, 15)
            server.wait(timeout=30)


if __name__ == "__main__":
    main()
