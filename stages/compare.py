"""Not a DVC stage: compare two evaluations of the same test scenes, scene by scene.

    python -m stages.compare outputs/evaluate_sft outputs/evaluate_rl [resamples=2000] [seed=0] [metric=pdms]
                             [frames=all|full|lite] [out=comparison.json]

Prints, for each planner row both runs have, run A's and run B's mean and the mean paired difference B - A with
its 95% interval from a cluster bootstrap over egos (pipeline.evaluation.compare); `frames=lite` keeps the scenes
that run B (decode.schedule=asd) planned as lite frames; `out=` also writes the rows as JSON.
"""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.evaluation.compare import baselines_agree, compare, read_scenes, restrict_frames
from pipeline.io import atomic_write_json
from stages.common import exit_on

USAGE = ("usage: python -m stages.compare EVAL_A EVAL_B [resamples=2000] [seed=0] [metric=pdms] [frames=all]"
         " [out=FILE]\n"
         "  EVAL_A, EVAL_B: eval.out folders (or their scenes.csv) of two runs of stages.evaluate")
OPTIONS = {"resamples": "2000", "seed": "0", "metric": "pdms", "frames": "all", "out": ""}


def _parse(args: list[str]) -> tuple[list[str], dict[str, str]]:
    paths, options = [], dict(OPTIONS)
    for arg in args:
        if "=" not in arg:
            paths.append(arg)
            continue
        key, value = arg.split("=", 1)
        if key not in OPTIONS:
            raise ValueError(f"{arg}: unknown option {key!r}; expected one of {list(OPTIONS)}")
        options[key] = value
    if len(paths) != 2:
        raise ValueError(f"expected two evaluation folders, got {len(paths)}\n{USAGE}")
    for key in ("resamples", "seed"):
        if not options[key].lstrip("-").isdigit():
            raise ValueError(f"{key}={options[key]}: expected a whole number")
    return paths, options


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in args):
        print(USAGE)
        raise SystemExit(0)
    with exit_on((ValueError, FileNotFoundError), 2):
        (path_a, path_b), options = _parse(args)
        a, b = read_scenes(path_a), read_scenes(path_b)
        metric = options["metric"]
        a, b = restrict_frames(a, b, options["frames"])
        result = compare(a, b, int(options["resamples"]), int(options["seed"]), metric)
    print(f"A = {a.path}\nB = {b.path}\n{len(a.keys)} scenes, {next(iter(result.values())).clusters} egos; "
          f"{metric} x100\n")
    print("| row | A | B | B - A [95%] |\n|---|---|---|---|")
    summary = {}
    for method, d in result.items():
        mean_a, mean_b = (100.0 * float(run.columns[f"{method}.{metric}"].mean()) for run in (a, b))
        print(f"| {method} | {mean_a:.1f} | {mean_b:.1f} | {100 * d.mean:+.1f} [{100 * d.low:+.1f}, "
              f"{100 * d.high:+.1f}] |")
        summary[method] = {"a": mean_a, "b": mean_b, "b_minus_a": d.as_dict(100.0)}
    if not baselines_agree(a, b):
        print("\nnote: the baselines score differently in the two runs (different pdms settings?): the planner "
              "rows were not judged by the same rules", file=sys.stderr)
    if options["out"]:
        atomic_write_json(Path(options["out"]), {"a": str(a.path), "b": str(b.path), "metric": metric,
                                                 "frames": options["frames"],
                                                 "scenes": len(a.keys), "rows": summary})


if __name__ == "__main__":
    main()
