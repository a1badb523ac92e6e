"""The planner: camera encoder, prompt-causal / action-bidirectional backbone, action head, prompt KV cache,
model sizes (spec.py) and checkpoints (checkpoint.py)."""
