"""The reference baselines on hand-built ScenarioNet databases: human log, constant velocity and PDM-Closed PDMS with
their sub-scores, for each kind of export the source handles, with its corrections and without them.

The databases are data_prep/scenarionet_synthetic.py's road (two lanes through a junction whose lane polygons stop,
connectors without polygons, a car ahead in the other lane, a pedestrian at the junction corner, a cone), with the
ego at 6 and at 10 m/s:

- nuScenes-style: the ego's length and width swapped, its position at the rear axle, and its track taken every 5th
  message of a 50 Hz CAN stream with 4 messages dropped; scored as the source corrects it (the defaults), then with
  the re-timing and the rear-axle shift off (data.scenarionet.retime_ego=[] ego_at_rear_axle=[]);
- Waymo-style: lanes without polygons, only a recorded width;
- Waymo-style with a red light: the ego's connector red until t = 8.5 s and the human ego braking to stand before
  it; scored with the light states, then exported without them (dynamic_map_states emptied, as nuScenes exports
  are): PDM-Closed then drives into the junction and its progress is the reference the human log is held to.

Every Sample of every scenario is scored (no train/test split: the baselines learn nothing), through the source's
own work units (data_prep.scenarionet), cameras off (the baselines do not look). `--database` adds a ScenarioNet
database of your own (a real export, or MetaDrive's procedural scenes: benchmarks/metadrive_scenes.py), scored the
same way with the source's default settings.

    .venv/bin/python benchmarks/bench_scenarionet.py [--database /tmp/metadrive_db --name "MetaDrive PG"]

Prints the table, writes outputs/benchmarks/scenarionet.json and the section between the results:scenarionet markers
of docs/data.md.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from data_prep import scenarionet
from data_prep import scenarionet_synthetic as fx
from data_prep.skips import SkipReport
from pipeline.config import load_config
from pipeline.evaluation.baselines import BASELINE_LABELS, BASELINES, METRIC_LABELS, METRICS, evaluate_baselines
from pipeline.evaluation.results import with_section
from pipeline.io import atomic_write_bytes, atomic_write_json
from pipeline.provenance import machine_record

REPO = Path(__file__).resolve().parent.parent
OUT = REPO / "outputs" / "benchmarks" / "scenarionet.json"
DOC = REPO / "docs" / "data.md"
SPEEDS = (6.0, 10.0)  # m/s, one scenario each
DROPPED = [101, 250, 251, 400]  # CAN messages missing from the nuScenes-style ego stream (0.08 s)
UNCORRECTED = ["data.scenarionet.retime_ego=[]", "data.scenarionet.ego_at_rear_axle=[]"]


def nuscenes_style() -> list[dict]:
    return [fx.scenario(f"nu{i}", ego=fx.can_ego_xy(DROPPED, speed=v), ego_size=(1.73, 4.08))
            for i, v in enumerate(SPEEDS)]


def waymo_style() -> list[dict]:
    return [fx.scenario(f"wo{i}", dataset="waymo", ego=fx.ego_xy(speed=v), features=fx.waymo_road())
            for i, v in enumerate(SPEEDS)]


def red_light_style() -> list[dict]:
    return [fx.red_light_scenario("rl0")]


def red_light_unexported() -> list[dict]:
    return [{**sd, "dynamic_map_states": {}} for sd in red_light_style()]


RED, UNLIT = "Waymo-style, red light ahead", "Waymo-style, red light ahead, exported without light states"
VARIANTS = (  # name, scenarios, settings
    ("nuScenes-style, corrected", nuscenes_style, []),
    ("nuScenes-style, not re-timed or moved to the box centre", nuscenes_style, UNCORRECTED),
    ("Waymo-style", waymo_style, []),
    (RED, red_light_style, []),
    (UNLIT, red_light_unexported, []),
)


def database_samples(db: Path, settings: list[str]) -> list:
    """Every Sample the source gives of the database (data.on_error=raise: a scenario it cannot read stops the
    benchmark rather than shrinking it unseen)."""
    cfg = load_config(["data.source=scenarionet", f"data.root={db}", "data.render.enabled=false",
                       "data.on_error=raise", *settings], path=None)
    report = SkipReport(cfg.data.on_error)
    return [s for unit in scenarionet.work_units(cfg) for s in scenarionet.unit_samples(unit, cfg, report)]


def score(name: str, samples: list, settings: list[str], start: float) -> dict:
    summary = evaluate_baselines(samples, load_config([], path=None).pdms)
    fixes = sorted({f for s in samples for f in s.meta.get("fixes", [])})
    return {**summary, "settings": settings, "fixes": fixes, "seconds": round(time.perf_counter() - start, 2)}


def measure(databases: list[tuple[str, Path]]) -> dict:
    load_at_start = os.getloadavg()[0]
    rows = {}
    with tempfile.TemporaryDirectory(prefix="rd2-sn-") as tmp:
        for i, (name, scenarios, settings) in enumerate(VARIANTS):
            start = time.perf_counter()
            db = fx.write_database(Path(tmp) / str(i), scenarios())
            rows[name] = score(name, database_samples(db, settings), settings, start)
    for name, db in databases:
        start = time.perf_counter()
        rows[name] = {**score(name, database_samples(db, []), [], start), "database": str(db)}
    return {"variants": rows, "machine": machine_record(load_at_start)}


def markdown(report: dict) -> str:
    header = "| Export | Method | " + " | ".join(METRIC_LABELS[m] for m in METRICS) + " |"
    added = [(name, row["database"]) for name, row in report["variants"].items() if "database" in row]
    command = "`" + " ".join(["benchmarks/bench_scenarionet.py", *(f"--database {db} --name '{name}'"
                                                                   for name, db in added)]) + "`"
    lines = [f"Measured by {command} (means x100 over every sample; the hand-built databases with the ego at "
             f"{' and '.join(f'{v:g}' for v in SPEEDS)} m/s).", "", header,
             "|---|---|" + "---:|" * len(METRICS)]
    for name, row in report["variants"].items():
        for method in BASELINES:
            cells = " | ".join(f"{row[method][m]:.1f}" for m in METRICS)
            lines.append(f"| {name} ({row['samples']} samples) | {BASELINE_LABELS[method]} | {cells} |")
    (corrected, _, _), (uncorrected, _, _) = VARIANTS[:2]
    on, off = report["variants"][corrected]["human"], report["variants"][uncorrected]["human"]
    lines += ["", f"Human log with the re-timing and rear-axle shift off against on: C {off['c']:.1f} / {on['c']:.1f}, "
              f"EP {off['ep']:.1f} / {on['ep']:.1f}, PDMS {off['pdms']:.1f} / {on['pdms']:.1f}."]
    lit, unlit = report["variants"][RED]["human"], report["variants"][UNLIT]["human"]
    lines += ["", f"Human log stopping at the red light, with the light states against without them: EP "
              f"{lit['ep']:.1f} / {unlit['ep']:.1f}, PDMS {lit['pdms']:.1f} / {unlit['pdms']:.1f} (PDM-Closed stops "
              "at the light only when the export has its state; NAVSIM v1's PDMS has no red-light term, so constant "
              "velocity, which drives through, is not marked down for it)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", type=Path, action="append", default=[], help="a ScenarioNet database to add")
    parser.add_argument("--name", action="append", default=[], help="its row name (one per --database)")
    args = parser.parse_args()
    if len(args.name) not in (0, len(args.database)):
        parser.error("--name: expected one per --database, or none")
    names = args.name or [db.name for db in args.database]
    report = measure(list(zip(names, args.database)))
    atomic_write_json(OUT, report)
    body = markdown(report)
    atomic_write_bytes(DOC, with_section(DOC.read_text(), body, "scenarionet", str(DOC)).encode())
    print(body)
    print(f"-> {OUT.relative_to(REPO)}, {DOC.relative_to(REPO)}")


if __name__ == "__main__":
    main()
