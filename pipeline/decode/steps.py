"""The decoding loop and its record: a sequence of steps (drafting, then AutoEdit), one batched forward pass
of the action block per step, every state kept for the RL rollout (paper eq. 15).

The record holds x^0 ... x^S for each row, each step's phase, which positions changed (the transition
indicator of eq. 17: unmasking while drafting, rewriting while editing), which positions the policy decided
(a drafting step: those it unmasked; an AutoEdit round: every position the commit rule put to it, rewritten or
kept), and log pi_old of each decided token under the sampling policy. `replay_log_probs` recomputes those
log-probabilities for all steps in one pass, with gradients when the caller wants them (the ratio's numerator).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from pipeline.decode.policy import policy_log_probs
from pipeline.decode.protocol import CachedPlanner
from pipeline.model.kv import PromptCache

PHASES = ("draft", "edit")


class StepResult(NamedTuple):
    tokens: torch.Tensor  # (R, 16) the state after the step
    committed: torch.Tensor  # (R, 16) bool: positions written this step (each one changes its token)
    log_prob: torch.Tensor  # (R, 16) log pi of the proposal at every position (kept where decided)
    decided: torch.Tensor  # (R, 16) bool: positions whose token after the step is the policy's choice


@dataclass(frozen=True)
class Step:
    phase: str  # one of PHASES
    update: Callable[[torch.Tensor, torch.Tensor], StepResult]  # (logits (R, 16, V), tokens (R, 16)) -> result


@dataclass(frozen=True)
class Rollout:
    states: torch.Tensor  # (R, S + 1, 16) int64: x^0 ... x^S
    phases: tuple[str, ...]  # (S,) each step's phase, one of PHASES
    changed: torch.Tensor  # (R, S, 16) bool: x^(s+1)_p != x^s_p
    decided: torch.Tensor  # (R, S, 16) bool: x^(s+1)_p was the policy's choice (changed, or kept by an edit round)
    log_probs: torch.Tensor  # (R, S, 16) float32: log pi_old(x^(s+1)_p | x^s) where decided, 0 elsewhere
    temperature: float  # of the sampling policy the log-probabilities are under

    @property
    def n_steps(self) -> int:
        return len(self.phases)

    @property
    def final(self) -> torch.Tensor:
        return self.states[:, -1]

    def in_phase(self, phase: str) -> torch.Tensor:
        """(S,) bool on the states' device: which steps belong to `phase`."""
        if phase not in PHASES:
            raise ValueError(f"phase '{phase}': expected one of {PHASES}")
        return torch.tensor([p == phase for p in self.phases], dtype=torch.bool, device=self.states.device)

    @property
    def drafted(self) -> torch.Tensor:
        """(R, 16) the state after the drafting steps (they come first), before any AutoEdit round."""
        return self.states[:, self.phases.count("draft")]


def run_steps(planner: CachedPlanner, cache: PromptCache, tokens: torch.Tensor, steps: Sequence[Step],
              temperature: float) -> Rollout:
    """Apply `steps` to (R, 16) tokens, row r reading prompt row r of `cache` (one row per action row: select
    the fan-out once with cache.select). No host sync inside the loop."""
    if not steps:
        raise ValueError("run_steps: expected at least one step")
    states, changed, decided, log_probs = [tokens], [], [], []
    for step in steps:
        if step.phase not in PHASES:
            raise ValueError(f"step phase '{step.phase}': expected one of {PHASES}")
        result = step.update(planner.action_logits(cache, tokens), tokens)
        changed.append(result.committed)
        decided.append(result.decided)
        log_probs.append(torch.where(result.decided, result.log_prob, torch.zeros_like(result.log_prob)))
        tokens = result.tokens
        states.append(tokens)
    return Rollout(states=torch.stack(states, dim=1), phases=tuple(s.phase for s in steps),
                   changed=torch.stack(changed, dim=1), decided=torch.stack(decided, dim=1),
                   log_probs=torch.stack(log_probs, dim=1), temperature=float(temperature))


def replay_log_probs(planner: CachedPlanner, cache: PromptCache, rollout: Rollout, rows: torch.Tensor | None = None,
                     temperature: float | None = None) -> torch.Tensor:
    """log pi(x^(s+1)_p | x^s) for every step and position, (R, S, 16), 0 where nothing was decided: all S states
    in one action pass. `rows` maps rollout rows to prompt rows of `cache` (None: row r to row r). Runs with
    whatever grad mode the caller is in; with the rollout's own model and temperature it reproduces
    rollout.log_probs."""
    r, s = rollout.changed.shape[:2]
    rows = torch.arange(r, device=rollout.states.device) if rows is None else rows
    inputs = rollout.states[:, :-1].flatten(0, 1)  # (R * S, 16), row-major: row r's steps together
    logits = planner.action_logits(cache, inputs, rows.repeat_interleave(s))
    logp = policy_log_probs(logits, rollout.temperature if temperature is None else temperature)
    taken = logp.gather(-1, rollout.states[:, 1:].flatten(0, 1)[..., None])[..., 0].view(r, s, -1)
    return torch.where(rollout.decided, taken, torch.zeros_like(taken))
