"""What AutoEdit did, and why it may do nothing: the diagnostics the evaluation, RL and the grid report.

- Outcomes: the share of scenes whose PDMS AutoEdit raised, lowered or left as it was (goal 0's draft against its
  plan after editing).
- Copy rate: on a DLM-style input (the expert's tokens, each masked with probability 1/2), the share of the visible
  non-goal positions where the model's argmax is the token it was shown. A model that copies what it sees keeps
  its own draft: greedy AutoEdit then has nothing to commit, whatever its threshold (docs/autoedit.md).
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.decode.protocol import CachedPlanner
from pipeline.model.kv import PromptCache
from pipeline.tokens import non_goal_positions

OUTCOMES = ("better", "worse", "unchanged")
COPY_MASK_SHARE = 0.5


def edit_outcomes(draft_pdms: np.ndarray, edited_pdms: np.ndarray) -> dict[str, float]:
    """Shares of scenes where AutoEdit raised (better), lowered (worse) or kept (unchanged) the PDMS."""
    diff = np.asarray(edited_pdms, dtype=np.float64) - np.asarray(draft_pdms, dtype=np.float64)
    if diff.size == 0:
        return dict.fromkeys(OUTCOMES, 0.0)
    return {"better": float((diff > 0).mean()), "worse": float((diff < 0).mean()),
            "unchanged": float((diff == 0).mean())}


@torch.no_grad()
def copy_rates(planner: CachedPlanner, cache: PromptCache, tokens: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
    """(B,) per scene of `cache`: the share of visible non-goal positions of the expert's (B, 16) `tokens`, each
    masked with probability COPY_MASK_SHARE, where the argmax is the visible token (1 where none is visible)."""
    masked = torch.rand(tokens.shape, generator=generator, device=tokens.device) < COPY_MASK_SHARE
    inputs = torch.where(masked, torch.full_like(tokens, planner.tokenizer.mask_id), tokens)
    visible = ~masked & non_goal_positions(tokens.device)
    same = (planner.action_logits(cache, inputs).argmax(-1) == tokens) & visible
    n = visible.sum(-1)
    return torch.where(n > 0, same.sum(-1) / n.clamp(min=1), torch.ones_like(n, dtype=torch.float32))
