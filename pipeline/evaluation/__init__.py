"""The evaluation harness: a planner evaluated on a split with PDMS next to the reference baselines, the
inference-budget sweeps, the bootstrap over egos, paired comparisons of two runs, the report files and figures."""
