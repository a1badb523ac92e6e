"""RL over the whole draft-and-edit rollout (paper §4.5, eq. 2 with eqs. 15-18): rollouts, rewards on Ray workers,
the clipped group objective with its credit forms, and the training loop (docs/rl.md)."""
