"""The evaluate stage's outputs under eval.out: metrics.json, table.md, the qualitative figures and the sweeps.

    outputs/evaluate/metrics.json           means x100 per method (human, constant_velocity, pdm_closed, draft,
                                            autoedit, best_of_N), counts, each planner row's PDMS difference
                                            to each baseline with its bootstrap interval, and under "data" the
                                            folders the checkpoint trained on and the one evaluated (sources
                                            named: pipeline.training.transfer)
    outputs/evaluate/table.md               the same as a markdown table
    outputs/evaluate/scenes.csv             per test scene: key, cluster (log|ego), every method's sub-scores
                                            and PDMS; what `python -m stages.compare` pairs two runs on
    outputs/evaluate/figures/goals.png      goal hypotheses, opacity by PDMS (paper Fig. 2)
    outputs/evaluate/figures/autoedit.png   drafts semi-transparent, final plans solid (paper Figs. 4-5)
    outputs/evaluate/sweeps/draft_edit.{csv,png}   PDMS vs S_draft and K (Fig. 6)
    outputs/evaluate/sweeps/goals.{csv,png}        best-of-N PDMS vs N and the NMS radius (Fig. 7)
"""

from __future__ import annotations

import csv
import io
import itertools
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import Config
from pipeline.evaluation import figures as viz
from pipeline.evaluation.compare import SCENES
from pipeline.evaluation.evaluate import evaluate, table
from pipeline.evaluation.sweeps import sweep_draft_edit, sweep_goals
from pipeline.io import atomic_write_bytes, atomic_write_json
from pipeline.model.planner import Planner
from pipeline.scene import Sample

SWEEP_FILES = {"draft_edit": ("sweeps/draft_edit.csv", "sweeps/draft_edit.png"),
               "goals": ("sweeps/goals.csv", "sweeps/goals.png")}


@dataclass
class Report:
    summary: dict  # what metrics.json holds
    table: str
    sweeps: dict[str, list[dict]] = field(default_factory=dict)  # sweep name -> rows
    files: list[Path] = field(default_factory=list)  # everything written, for MLflow


def write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(path, buf.getvalue().encode())


def cross_dataset(data: dict) -> bool:
    """The checkpoint records what it trained on, and the evaluated folder is none of it."""
    evaluated = data["evaluated_on"]["content_hash"]
    return bool(data["trained_on"]) and all(f["content_hash"] != evaluated for f in data["trained_on"])


def data_line(data: dict, off_grid: float) -> str:
    """The table's line saying what the checkpoint trained on, what it is evaluated on, and the share of the
    evaluated experts its token grid cannot express."""
    def named(folder: dict) -> str:
        sources = "+".join(folder["sources"]) if folder["sources"] is not None else "sources unknown"
        share = f", share {folder['share']:g}" if folder.get("share") is not None else ""
        stage = ", RL scenes" if folder.get("stage") == "rl" else ""
        return f"{sources} ({folder['location']}{share}{stage})"

    trained = "; ".join(named(f) for f in data["trained_on"])
    return (f"\nTrained on {trained}; evaluated on {named(data['evaluated_on'])}; {100 * off_grid:.0f}% of the "
            "evaluated experts leave the checkpoint's token grid.\n")


def run_report(planner: Planner, samples: Callable[[int], Iterable[Sample]], cfg: Config,
               progress: Callable[[int], None] | None = None, data: dict | None = None) -> Report:
    """Evaluate, sweep and write everything under cfg.eval.out. `samples(n)` yields the first n test samples
    (0: all; see first_samples); `progress(n)` is told each time the evaluation has scored n more. `data` (what
    pipeline.training.transfer.check_transfer returns) goes into metrics.json, and under the table when the
    evaluation is a cross-dataset one."""
    ev, out = cfg.eval, Path(cfg.eval.out)
    sweeps = ev.sweeps
    result = evaluate(planner, samples(ev.max_samples), cfg, progress)
    navtest = (ev.filter_cv_max, ev.filter_human_min) if ev.navtest_filter else None
    summary = result.summary(ev.bootstrap_resamples, ev.seed, navtest)
    text = table(summary, ev.label, ev.best_of)
    if data is not None:
        summary = {**summary, "data": data}
        if cross_dataset(data):
            text += data_line(data, summary["experts_off_grid"])
    report = Report(summary, text)
    atomic_write_json(out / "metrics.json", summary)
    atomic_write_bytes(out / "table.md", report.table.encode())
    write_csv(out / SCENES, result.scene_rows())
    report.files += [out / "metrics.json", out / "table.md", out / SCENES]
    figures = [("figures/goals.png", result.goal_figures, viz.goals_panel,
                f"Goal hypotheses (final plans, opacity = PDMS); the {len(result.goal_figures)} test scenes "
                "with the widest PDMS spread over goals"),
               ("figures/autoedit.png", result.edit_figures, viz.autoedit_panel,
                "AutoEdit: drafts semi-transparent, final plans solid (PDMS draft \u2192 final); the "
                f"{len(result.edit_figures)} test scenes AutoEdit changed most")]
    for name, scenes, panel, title in figures:
        if not scenes:  # eval.figures = 0: no figure, and no previous run's figure either
            (out / name).unlink(missing_ok=True)
            continue
        viz.save_figure(viz.scene_grid(scenes, panel, title), out / name)
        report.files.append(out / name)

    n_sweep = ev.sweep_samples or ev.max_samples
    for name in SWEEP_FILES:
        csv_path, png_path = (out / p for p in SWEEP_FILES[name])
        if name not in sweeps:  # a previous run's sweep would pass for this one's
            csv_path.unlink(missing_ok=True)
            png_path.unlink(missing_ok=True)
            continue
        if name == "draft_edit":
            rows = sweep_draft_edit(planner, samples(n_sweep), cfg, ev.sweep_steps)
            fig = viz.sweep_draft_edit_figure(rows)
        else:
            rows = sweep_goals(planner, samples(n_sweep), cfg, list(ev.sweep_radii), ev.best_of)
            fig = viz.sweep_goals_figure(rows)
        write_csv(csv_path, rows)
        viz.save_figure(fig, png_path)
        report.sweeps[name] = rows
        report.files += [csv_path, png_path]
    return report


def first_samples(source: Callable[[], Iterable[Sample]], stride: int = 1) -> Callable[[int], Iterable[Sample]]:
    """n -> the first n of every stride-th sample of a fresh pass over source() (0: all of them)."""
    return lambda n: itertools.islice(itertools.islice(source(), 0, None, stride), n or None)
