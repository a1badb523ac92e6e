"""PDMS aggregation (navsim_pdms.md §1): NC * DAC * (5 EP + 5 TTC + 2 C + 0 DDC) / 12.

EP is each proposal's progress, masked by NC * DAC, over the best masked progress of the proposals scored
together; if that best is <= 5 m every proposal gets EP 1 (0 where NC * DAC = 0). NAVSIM scores each agent
trajectory together with the PDM-Closed reference, so EP is normalised within that pair.
"""

from __future__ import annotations

import numpy as np

from pipeline.pdms import constants as C
from pipeline.pdms.metrics import ProposalMetrics

_WEIGHTS = np.array([C.WEIGHT_EP, C.WEIGHT_TTC, C.WEIGHT_C, C.WEIGHT_DDC])


def _ep(masked: np.ndarray, multiplier: np.ndarray, best: np.ndarray, threshold: float) -> np.ndarray:
    above = best > threshold
    ratio = np.divide(masked, best, out=np.zeros_like(masked), where=above)
    return np.where(above, ratio, np.where(multiplier == 0.0, 0.0, 1.0))


def _pdms(m: ProposalMetrics, ep: np.ndarray) -> np.ndarray:
    weighted = (np.stack([ep, m.ttc, m.c, m.ddc]) * _WEIGHTS[:, None]).sum(axis=0) / _WEIGHTS.sum()
    return m.nc * m.dac * weighted


def batch_scores(m: ProposalMetrics, threshold: float = C.PROGRESS_THRESHOLD_M) -> tuple[np.ndarray, np.ndarray]:
    """All proposals scored together (as PDM-Closed scores its own proposals) -> (ep, pdms)."""
    multiplier = m.nc * m.dac
    masked = m.progress_m * multiplier
    ep = _ep(masked, multiplier, np.full_like(masked, masked.max(initial=0.0)), threshold)
    return ep, _pdms(m, ep)


def paired_scores(reference: ProposalMetrics, candidates: ProposalMetrics,
                  threshold: float = C.PROGRESS_THRESHOLD_M) -> dict[str, np.ndarray]:
    """Each candidate scored in a pair with the one-proposal reference -> EP and PDMS of both rows."""
    ref_multiplier = reference.nc * reference.dac  # (1,)
    ref_masked = reference.progress_m * ref_multiplier
    multiplier = candidates.nc * candidates.dac
    masked = candidates.progress_m * multiplier
    best = np.maximum(masked, ref_masked)
    ep = _ep(masked, multiplier, best, threshold)
    ref_ep = _ep(np.broadcast_to(ref_masked, best.shape), np.broadcast_to(ref_multiplier, best.shape), best,
                 threshold)
    ref_pdms = ref_multiplier * ((C.WEIGHT_EP * ref_ep + C.WEIGHT_TTC * reference.ttc + C.WEIGHT_C * reference.c
                                  + C.WEIGHT_DDC * reference.ddc) / _WEIGHTS.sum())
    return {"ep": ep, "pdms": _pdms(candidates, ep), "reference_ep": ref_ep, "reference_pdms": ref_pdms}
