"""The ablation grid's layout and its tables: which folder holds each cell, and the paper's tables aggregated
from the cells' evaluations (the `report` stage).

    rows = table_rows(cfg.grid)                      # Table 3's rows, then the credit ablation's
    scores = {r.key: read_row(r) for r in rows}      # each row's scenes, averaged over its seeds
    tables = build_tables(cfg.grid, scores, resamples=2000)

A row is one training regime (an SFT variant, or RL of one variant with one credit form) over every seed. Its per-scene
scores are the mean over seeds, so a paired difference between two rows compares the same scenes under the
same seeds, and its 95% interval is the cluster bootstrap over egos of pipeline.evaluation.bootstrap.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.config import GridConfig
from pipeline.evaluation.baselines import METRIC_LABELS, METRICS
from pipeline.evaluation.bootstrap import ClusterBootstrap
from pipeline.evaluation.compare import SceneScores, aligned, read_scenes
from pipeline.evaluation.editing import edit_outcomes

SFT, RL = "sft", "rl"
DRAFT, AUTOEDIT = "draft", "autoedit"
# How the paper's tables name the grid's levels; a level without an entry is shown by its name.
LABELS = {"dlm": "DLM", "dacf": "+ DACF", "sap": "+ SAP", "composed": "composed credit",
          "draft": "drafting-only credit", "changed": "composed credit, rewrites only (eq. 17)",
          "paper": "paper's form", "masked": "+ L_DLM on masked positions", "cleangoal": "+ SAP with the clean goal",
          "scatter": "+ token scatter", "selfpairs": "+ self-correction pairs"}


def rl_level(variant: str, credit: str) -> str:
    """An RL cell's level: the SFT variant it tunes and its credit form."""
    return f"{variant}-{credit}"


def checkpoint_dir(grid: GridConfig, kind: str, level: str, seed: int) -> Path:
    """Where cell (kind, level, seed) trains: grid.out/sft/<variant>-s<seed> or grid.out/rl/<variant>-<credit>-s<seed>
    (the level of rl_level)."""
    return Path(grid.out) / kind / f"{level}-s{seed}"


def evaluation_dir(grid: GridConfig, kind: str, level: str, seed: int) -> Path:
    """Where the cell's checkpoint is evaluated on the test split: grid.out/evaluate/<kind>-<level>-s<seed>."""
    return Path(grid.out) / "evaluate" / f"{kind}-{level}-s{seed}"


def final_checkpoint(grid: GridConfig) -> Path:
    """The grid's last training regime: RL of the first grid.rl_from variant with the reference credit form, the
    first seed."""
    return checkpoint_dir(grid, RL, rl_level(grid.rl_from[0], grid.credits[0]), grid.seeds[0]) / "last.ckpt"


@dataclass(frozen=True)
class Row:
    key: str  # "sft-dlm", "rl-sap-composed", ...
    label: str
    evaluations: tuple[Path, ...]  # one eval.out per seed
    seeds: tuple[int, ...]


def rl_label(grid: GridConfig, variant: str, credit: str) -> str:
    """'+ RL (composed credit)', with the variant it tunes named first where RL tunes more than one."""
    label = f"+ RL ({LABELS.get(credit, credit)})"
    return label if len(grid.rl_from) == 1 else f"{LABELS.get(variant, variant)} {label}"


def table_rows(grid: GridConfig) -> list[Row]:
    """Every SFT variant in order, then RL of each rl_from variant with each credit form."""
    def row(kind: str, level: str, label: str) -> Row:
        return Row(f"{kind}-{level}", label, tuple(evaluation_dir(grid, kind, level, s) for s in grid.seeds),
                   tuple(grid.seeds))

    return ([row(SFT, v, LABELS.get(v, v)) for v in grid.variants]
            + [row(RL, rl_level(v, c), rl_label(grid, v, c)) for v in grid.rl_from for c in grid.credits])


@dataclass(frozen=True)
class RowScores:
    row: Row
    keys: list[str]
    groups: list[str]
    columns: dict[str, np.ndarray]  # "<method>.<metric>" -> per scene, the mean over seeds (fractions)
    seed_means: dict[str, list[float]]  # method -> each seed's mean PDMS x100
    edited_tokens: np.ndarray  # per scene, the mean over seeds of the tokens AutoEdit rewrote
    copy_visible: np.ndarray | None  # per scene, the mean over seeds of the copy rate (None: not evaluated)

    def mean(self, method: str, metric: str = "pdms") -> float:
        return 100.0 * float(self.columns[f"{method}.{metric}"].mean())


def _edited(run: SceneScores) -> np.ndarray:
    values = run.extra.get("autoedit_tokens")
    if values is None:
        raise ValueError(f"{run.path}: expected an autoedit_tokens column (the evaluate stage writes it)")
    return values


def read_row(row: Row) -> RowScores:
    """The row's seeds' scenes.csv, checked to hold the same scenes in the same clusters, averaged per scene."""
    runs = [read_scenes(p) for p in row.evaluations]
    first = runs[0]
    order = [aligned(first, run) for run in runs]
    columns = {c: np.mean([run.columns[c][i] for run, i in zip(runs, order)], axis=0)
               for c in first.columns if all(c in run.columns for run in runs)}
    methods = [m for m in first.methods if f"{m}.pdms" in columns]
    seed_means = {m: [100.0 * float(run.columns[f"{m}.pdms"].mean()) for run in runs] for m in methods}
    edited = np.mean([_edited(run)[i] for run, i in zip(runs, order)], axis=0)
    copies = None
    if all("copy_visible" in run.extra for run in runs):
        copies = np.mean([run.extra["copy_visible"][i] for run, i in zip(runs, order)], axis=0)
    return RowScores(row, first.keys, first.groups, columns, seed_means, edited, copies)


def _paired(a: RowScores, b: RowScores, method_a: str, method_b: str, bootstrap: ClusterBootstrap) -> dict:
    """B's method_b PDMS minus A's method_a PDMS, scene by scene (both in the bootstrap's scene order), x100, with
    its 95% interval."""
    diff = b.columns[f"{method_b}.pdms"] - a.columns[f"{method_a}.pdms"]
    return bootstrap.mean(diff).as_dict(100.0)


def _as_scenes(scores: RowScores) -> SceneScores:
    return SceneScores(scores.row.evaluations[0], scores.keys, scores.groups, scores.columns, [])


def _in_order_of(reference: RowScores, scores: RowScores) -> RowScores:
    """`scores` with its scenes in reference's order, after checking both evaluated the same scenes."""
    index = aligned(_as_scenes(reference), _as_scenes(scores))
    return RowScores(scores.row, reference.keys, reference.groups, {c: v[index] for c, v in scores.columns.items()},
                     scores.seed_means, scores.edited_tokens[index],
                     None if scores.copy_visible is None else scores.copy_visible[index])


def _spread(values: Sequence[float]) -> float | None:
    """The seeds' standard deviation (None for one seed)."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 4)


def _fmt_spread(value: float | None) -> str:
    return "–" if value is None else f"±{value:.1f}"


def _metrics(scores: RowScores, method: str) -> dict:
    return {m: scores.mean(method, m) for m in METRICS}


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    rows: list[dict]  # CSV rows of plain values: the row's key and label, then its numbers
    markdown: str


def _fmt_delta(d: dict | None) -> str:
    return "" if d is None else f"{d['mean']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}]"


def _markdown(header: list[str], lines: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    out += ["| " + " | ".join(cells) + " |" for cells in lines]
    return "\n".join(out) + "\n"


def _delta_columns(prefix: str, d: dict | None) -> dict:
    keys = ("mean", "low", "high")
    return {f"{prefix}_{k}": (None if d is None else round(d[k], 4)) for k in keys}


def components_table(chain: list[RowScores], bootstrap: ClusterBootstrap) -> Table:
    """Table 3: each training component's draft (no AutoEdit), the paired PDMS change from the row above."""
    rows, lines = [], []
    for i, s in enumerate(chain):
        delta = _paired(chain[i - 1], s, DRAFT, DRAFT, bootstrap) if i else None
        metrics = _metrics(s, DRAFT)
        spread = _spread(s.seed_means[DRAFT])
        rows.append({"key": s.row.key, "row": s.row.label, **{m: round(v, 4) for m, v in metrics.items()},
                     "pdms_seed_sd": _round(spread), "seeds": len(s.row.seeds),
                     **_delta_columns("delta_vs_above", delta)})
        lines.append([s.row.label, *(f"{metrics[m]:.1f}" for m in METRICS), _fmt_spread(spread), _fmt_delta(delta)])
    header = ["Training", *(METRIC_LABELS[m] for m in METRICS), "PDMS seed sd", "Δ PDMS vs row above [95% CI]"]
    return Table("table3_components", "Table 3: training components (draft, without AutoEdit)", rows,
                 _markdown(header, lines))


def autoedit_table(regimes: list[RowScores], bootstrap: ClusterBootstrap) -> Table:
    """Table 1: each training regime's draft and its plan after AutoEdit, the paired gain, how much was edited,
    on how many scenes editing raised / lowered the (seed-mean) PDMS, and the copy rate at visible positions."""
    rows, lines = [], []
    for s in regimes:
        gain = _paired(s, s, DRAFT, AUTOEDIT, bootstrap)
        draft, edited = s.mean(DRAFT), s.mean(AUTOEDIT)
        tokens = float(s.edited_tokens.mean())
        share = float((s.edited_tokens > 0).mean())
        outcome = edit_outcomes(s.columns[f"{DRAFT}.pdms"], s.columns[f"{AUTOEDIT}.pdms"])
        copy = None if s.copy_visible is None else float(s.copy_visible.mean())
        rows.append({"key": s.row.key, "row": s.row.label, "draft_pdms": round(draft, 4),
                     "autoedit_pdms": round(edited, 4), **_delta_columns("autoedit_gain", gain),
                     "autoedit_tokens_mean": round(tokens, 4), "scenes_edited": round(share, 4),
                     **{f"scenes_{k}": round(v, 4) for k, v in outcome.items()}, "copy_rate_visible": _round(copy),
                     "autoedit_seed_sd": _round(_spread(s.seed_means[AUTOEDIT]))})
        lines.append([s.row.label, f"{draft:.1f}", f"{edited:.1f}", _fmt_delta(gain), f"{tokens:.2f}",
                      f"{100 * share:.0f}%", f"{100 * outcome['better']:.0f}% / {100 * outcome['worse']:.0f}%",
                      "–" if copy is None else f"{100 * copy:.0f}%"])
    header = ["Training", "Draft PDMS", "+ AutoEdit PDMS", "AutoEdit gain [95% CI]", "Tokens rewritten / scene",
              "Scenes edited", "Scenes better / worse", "Copy rate (visible)"]
    return Table("table1_autoedit", "Table 1: AutoEdit gain across training regimes", rows, _markdown(header, lines))


def credit_table(groups: list[list[RowScores]], bootstrap: ClusterBootstrap) -> Table:
    """The credit ablation (section 4.4): per RL-tuned variant, every credit form against its first (composed),
    draft and + AutoEdit."""
    # one RL-tuned variant: its reference row by name; several: each group's own first row
    reference_label = groups[0][0].row.label if len(groups) == 1 else "the variant's first credit form"
    rows, lines = [], []
    for credits in groups:
        group_rows, group_lines = _credit_rows(credits, bootstrap)
        rows += group_rows
        lines += group_lines
    header = ["RL credit", "Draft PDMS ± seed sd", f"Δ vs {reference_label}", "+ AutoEdit PDMS ± seed sd",
              f"Δ vs {reference_label}", "AutoEdit gain [95% CI]"]
    return Table("credit_ablation", "Credit ablation: RL credit forms", rows,
                 _markdown(header, lines))


def _credit_rows(credits: list[RowScores], bootstrap: ClusterBootstrap) -> tuple[list[dict], list[list[str]]]:
    """One RL-tuned variant's credit forms against its first: (CSV rows, markdown cells)."""
    reference, rows, lines = credits[0], [], []
    for s in credits:
        cells, row = [s.row.label], {"key": s.row.key, "row": s.row.label}
        for method in (DRAFT, AUTOEDIT):
            delta = _paired(reference, s, method, method, bootstrap) if s is not reference else None
            row.update({f"{method}_pdms": round(s.mean(method), 4),
                        f"{method}_seed_sd": _round(_spread(s.seed_means[method])),
                        **_delta_columns(f"{method}_delta_vs_reference", delta)})
            cells += [f"{s.mean(method):.1f} {_fmt_spread(_spread(s.seed_means[method]))}", _fmt_delta(delta)]
        gain = _paired(s, s, DRAFT, AUTOEDIT, bootstrap)
        row.update(_delta_columns("autoedit_gain", gain))
        cells.append(_fmt_delta(gain))
        rows.append(row)
        lines.append(cells)
    return rows, lines


def build_tables(grid: GridConfig, scores: dict[str, RowScores], resamples: int, seed: int = 0) -> list[Table]:
    """Table 3, Table 1 and the credit ablation from the rows' scores (keyed by Row.key)."""
    reference = scores[f"{SFT}-{grid.variants[0]}"]
    scores = {key: _in_order_of(reference, s) for key, s in scores.items()}
    variants = [scores[f"{SFT}-{v}"] for v in grid.variants]
    tuned = [[scores[f"{RL}-{rl_level(v, c)}"] for c in grid.credits] for v in grid.rl_from]
    chain = variants + [tuned[0][0]]  # DLM -> + DACF -> + SAP -> + RL, as the paper's Table 3
    bootstrap = ClusterBootstrap(reference.groups, resamples, seed)
    regimes = variants + [credits[0] for credits in tuned]  # Table 1: every SFT variant, and each one RL tuned
    return [components_table(chain, bootstrap), autoedit_table(regimes, bootstrap),
            credit_table(tuned, bootstrap)]
