"""The official NAVSIM v1.1 outputs on the golden scenes, layer by layer (pdms_golden/README.md).

1. scorer on the official simulated states; 2. plan -> 41 reference states; 3. LQR + bicycle rollout;
4. end to end, through the public frame-agnostic Scorer API. Tolerances are the README's: discrete values
and event lists exact, EP / PDMS / progress 1e-6, states 1e-6 per element.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.pdms.aggregate import paired_scores
from pipeline.pdms.comfort import ComfortFilters
from pipeline.pdms.constants import COMFORT_TESTS
from pipeline.pdms.golden import GoldenCase, load_golden
from pipeline.pdms.metrics import ProposalMetrics, evaluate
from pipeline.pdms.scorer import Scorer
from pipeline.pdms.simulation import simulate
from pipeline.pdms.trajectory import plan_to_reference
from tests.conftest import PDMS_GOLDEN_DIR

NAMES = sorted(p.stem for p in PDMS_GOLDEN_DIR.glob("*.json")) or ["(absent)"]  # the fixture skips if absent
FILTERS = ComfortFilters()


@pytest.fixture
def case(pdms_golden_dir: Path, request) -> GoldenCase:
    return load_golden(pdms_golden_dir / f"{request.param}.json")


def test_all_golden_files_are_covered(pdms_golden_dir: Path):
    assert len(list(pdms_golden_dir.glob("*.json"))) == 54


def _row(m: ProposalMetrics, i: int) -> ProposalMetrics:
    return ProposalMetrics(**{k: v[i:i + 1] for k, v in vars(m).items()})


def _step(seconds: float) -> float:
    return np.inf if np.isinf(seconds) else float(round(seconds / 0.1))


def _events(events: list[dict]) -> list[tuple]:
    return sorted(tuple(sorted(e.items())) for e in events)


def _assert_row(m: ProposalMetrics, i: int, ep: float, pdms: float, row: dict, where: str) -> None:
    got = {"NC": m.nc[i], "DAC": m.dac[i], "TTC": m.ttc[i], "C": m.c[i], "DDC": m.ddc[i]}
    assert got == {k: row[k] for k in got}, where
    np.testing.assert_allclose([ep, pdms, m.progress_m[i]], [row["EP"], row["PDMS"], row["progress_raw_m"]],
                               rtol=0, atol=1e-6, err_msg=where)
    assert m.collision_time_idx[i] == _step(row["collision_time_s"]), where
    assert m.ttc_time_idx[i] == _step(row["ttc_time_s"]), where
    assert dict(zip(COMFORT_TESTS, m.comfort_tests[i].tolist())) == row["comfort_tests"], where
    areas = {"multiple_lanes": m.multiple_lanes, "non_drivable_area": m.non_drivable, "oncoming_traffic": m.oncoming}
    assert {k: np.flatnonzero(v[i]).tolist() for k, v in areas.items()} == row["ego_areas"], where
    assert _events(m.contacts[i]) == _events(row["debug_events"]["contacts"]), where
    assert _events(m.ttc_hits[i]) == _events(row["debug_events"]["ttc_hits"]), where


def _assert_pair(case: GoldenCase, states: np.ndarray, pair: dict, where: str) -> None:
    m = evaluate(case.scene, states, FILTERS)
    scores = paired_scores(_row(m, 0), _row(m, 1))
    _assert_row(m, 1, scores["ep"][0], scores["pdms"][0], pair["agent"], f"{where} agent")
    _assert_row(m, 0, scores["reference_ep"][0], scores["reference_pdms"][0], pair["reference"], f"{where} reference")


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (a - b))))


def _assert_states(got: np.ndarray, expected: np.ndarray, where: str) -> None:
    diff = np.abs(got - expected)
    diff[:, 2] = _angle_diff(got[:, 2], expected[:, 2])
    worst = np.unravel_index(diff.argmax(), diff.shape)
    assert diff.max() <= 1e-6, f"{where}: max deviation {diff.max():.3g} at (step, field) {worst}"


@pytest.mark.parametrize("case", NAMES, indirect=True)
def test_layer1_scorer_on_official_states(case: GoldenCase):
    for pair in case.pairs:
        states = np.stack([np.array(pair[role]["simulated_states"]) for role in ("reference", "agent")])
        _assert_pair(case, states, pair, f"{case.name} pair {pair['agent_index']}")


@pytest.mark.parametrize("case", NAMES, indirect=True)
def test_layer2_reference_states(case: GoldenCase):
    poses = plan_to_reference(case.proposals, case.scene.ego_state[:3], case.scene.timestamp_us)
    for pair in case.pairs:
        for role, index in (("reference", pair["reference_index"]), ("agent", pair["agent_index"])):
            expected = np.array(pair[role]["interpolated_states"])[:, :3]
            _assert_states(poses[index], expected, f"{case.name} {role} {index}")


@pytest.mark.parametrize("case", NAMES, indirect=True)
def test_layer3_simulation_on_official_references(case: GoldenCase):
    for pair in case.pairs:
        for role in ("reference", "agent"):
            reference = np.array(pair[role]["interpolated_states"])[None, :, :3]
            expected = np.array(pair[role]["simulated_states"])
            got = simulate(reference, expected[0], case.scene.ego.wheel_base)[0]
            _assert_states(got, expected, f"{case.name} {role} pair {pair['agent_index']}")


@pytest.mark.parametrize("case", NAMES, indirect=True)
def test_layer4_end_to_end(case: GoldenCase):
    scorer = Scorer()
    poses = plan_to_reference(case.proposals, case.scene.ego_state[:3], case.scene.timestamp_us)
    prepared = scorer.prepare_scene(case.scene, poses[0])  # proposal 0 stands in for PDM-Closed
    _assert_states(prepared.reference_states[0], np.array(case.pairs[0]["reference"]["simulated_states"]),
                   f"{case.name} reference")
    scores = scorer.score_prepared(prepared, case.proposals[1:])
    sims = simulate(poses, case.scene.ego_state, case.scene.ego.wheel_base)
    for pair in case.pairs:
        i = pair["agent_index"]
        where = f"{case.name} pair {i}"
        _assert_states(sims[i], np.array(pair["agent"]["simulated_states"]), where)
        _assert_pair(case, sims[[0, i]], pair, where)
        row = pair["agent"]
        got = {k: scores[k][i - 1] for k in ("nc", "dac", "ttc", "c", "ddc")}
        assert got == {"nc": row["NC"], "dac": row["DAC"], "ttc": row["TTC"], "c": row["C"], "ddc": row["DDC"]}, where
        np.testing.assert_allclose([scores["ep"][i - 1], scores["pdms"][i - 1], scores["progress_m"][i - 1]],
                                   [row["EP"], row["PDMS"], row["progress_raw_m"]], rtol=0, atol=1e-6, err_msg=where)
