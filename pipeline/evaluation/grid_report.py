"""The `report` stage's outputs under grid.report: the grid's tables as Markdown and CSV, their figures, the
final checkpoint's sweeps, report.md holding them all, and metrics.json for `dvc metrics show`.

    outputs/report/table3_components.{md,csv}   Table 3 (draft PDMS by training component)
    outputs/report/table1_autoedit.{md,csv}     Table 1 (AutoEdit gain by training regime)
    outputs/report/credit_ablation.{md,csv}     composed vs drafting-only credit
    outputs/report/figures/*.png                the tables as bar charts; the sweeps (Figs. 6-7)
    outputs/report/sweeps/*.csv                 the sweeps' rows (for `dvc plots show`)
    outputs/report/report.md                    everything above, with where it came from
    outputs/report/metrics.json                 every table row's numbers, keyed by table and row
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from pipeline.evaluation.figures import save_figure
from pipeline.evaluation.grid import Table
from pipeline.evaluation.report import SWEEP_FILES
from pipeline.io import atomic_write_bytes, atomic_write_json


@dataclass(frozen=True)
class Provenance:
    """What a report says it was made from."""

    commit: str
    data_hash: str
    recipe: str  # the settings that differ from the schema's defaults, as a dotlist, or "defaults"
    machine: str
    samples: int  # test scenes each cell was evaluated on
    seeds: Sequence[int]
    resamples: int

    def line(self) -> str:
        return (f"Code `{self.commit}`, data `{self.data_hash[:12]}`, {self.samples} test scenes per cell, seeds "
                f"{', '.join(map(str, self.seeds))}, {self.resamples} bootstrap resamples over egos; machine: "
                f"{self.machine}. Settings: {self.recipe}.")


def _csv(rows: list[dict]) -> bytes:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue().encode()


def _bars(labels: list[str], series: dict[str, tuple[list[float], list[float]]], title: str) -> Figure:
    """Grouped bars: for each series its PDMS per row and the seeds' sd as the error bar (none for one seed)."""
    fig = Figure(figsize=(1.6 + 1.3 * len(labels), 3.6), layout="constrained")
    ax = fig.add_subplot()
    width = 0.8 / len(series)
    x = np.arange(len(labels))
    for i, (name, (values, spread)) in enumerate(series.items()):
        errors = None if all(v is None for v in spread) else [v or 0.0 for v in spread]  # None: one seed
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width, yerr=errors, capsize=3, label=name)
    ax.set_xticks(x, labels, rotation=15)
    ax.set_ylabel("PDMS")
    low = min(min(v) for v, _ in series.values())
    ax.set_ylim(max(0.0, low - 10.0), 100.0)
    ax.set_title(title, fontsize=10)
    if len(series) > 1:
        ax.legend(fontsize=8)
    return fig


def table_figure(table: Table) -> Figure:
    labels = [r["row"] for r in table.rows]
    if "pdms" in table.rows[0]:  # Table 3
        series = {"draft": ([r["pdms"] for r in table.rows], [r["pdms_seed_sd"] for r in table.rows])}
    elif "draft_seed_sd" in table.rows[0]:  # the credit ablation
        series = {m: ([r[f"{m}_pdms"] for r in table.rows], [r[f"{m}_seed_sd"] for r in table.rows])
                  for m in ("draft", "autoedit")}
    else:  # Table 1
        series = {"draft": ([r["draft_pdms"] for r in table.rows], [None] * len(labels)),
                  "+ AutoEdit": ([r["autoedit_pdms"] for r in table.rows],
                                 [r["autoedit_seed_sd"] for r in table.rows])}
    return _bars(labels, series, table.title)


def table_metrics(tables: list[Table]) -> dict:
    """Table name -> row key -> its numbers (what metrics.json holds and MLflow logs)."""
    return {t.name: {r["key"]: {k: v for k, v in r.items() if k not in ("key", "row") and v is not None}
                     for r in t.rows} for t in tables}


def write_report(tables: list[Table], out: Path, sweeps_from: Path, provenance: Provenance) -> list[Path]:
    """Everything under `out`; -> the files written. `sweeps_from`: the eval.out of the final checkpoint's
    evaluation, whose sweeps are copied in."""
    written = []
    parts = [f"# Ablation grid\n\n{provenance.line()}\n"]
    for table in tables:
        for suffix, data in (("md", table.markdown.encode()), ("csv", _csv(table.rows))):
            atomic_write_bytes(out / f"{table.name}.{suffix}", data)
            written.append(out / f"{table.name}.{suffix}")
        figure = out / "figures" / f"{table.name}.png"
        save_figure(table_figure(table), figure)
        written.append(figure)
        parts.append(f"## {table.title}\n\n{table.markdown}\n![{table.title}](figures/{table.name}.png)\n")
    for name, files in SWEEP_FILES.items():
        sources = [sweeps_from / f for f in files]
        if not all(p.is_file() for p in sources):
            raise FileNotFoundError(f"{sweeps_from}: no {name} sweep ({', '.join(files)}); the final checkpoint's "
                                    "evaluation runs with eval.sweep=all")
        for source in sources:
            target = out / ("sweeps" if source.suffix == ".csv" else "figures") / source.name
            atomic_write_bytes(target, source.read_bytes())
            written.append(target)
        parts.append(f"## Sweep: {name} (final checkpoint)\n\n![{name}](figures/{Path(files[1]).name})\n")
    atomic_write_bytes(out / "report.md", "\n".join(parts).encode())
    atomic_write_json(out / "metrics.json", table_metrics(tables))
    return [*written, out / "report.md", out / "metrics.json"]
