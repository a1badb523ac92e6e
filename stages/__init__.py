"""One thin CLI module per DVC stage: `python -m stages.<name> key=value ...`; and `stages.compare`, which pairs
two evaluations scene by scene."""
