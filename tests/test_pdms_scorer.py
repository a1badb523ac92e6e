"""The Scorer API: aggregation by hand, Sample -> scene, PDM-Closed, caching, pickling, batching, processes."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from pipeline.config import PDMSConfig
from pipeline.errors import DataError
from pipeline.pdms import SCORE_KEYS, Scorer, constant_velocity_trajectory, pdm_closed_trajectory, score, score_many
from pipeline.pdms import constants as C
from pipeline.pdms.aggregate import batch_scores, paired_scores
from pipeline.pdms.metrics import ProposalMetrics
from pipeline.pdms.pdm_closed import forecast_objects
from pipeline.pdms.sample_scene import scene_from_sample
from pipeline.pdms.synthetic import ObjectSpec, busy_road, straight_road
from pipeline.scene import EgoParams, MapPolygon


def _metrics(nc, dac, progress, ttc=None, c=None) -> ProposalMetrics:
    n = len(nc)
    ones = np.ones(n)
    empty = np.zeros((n, C.NUM_STATES), bool)
    return ProposalMetrics(nc=np.array(nc, float), dac=np.array(dac, float), ddc=ones,
                           ttc=ones if ttc is None else np.array(ttc, float),
                           c=ones if c is None else np.array(c, float),
                           progress_m=np.array(progress, float), collision_time_idx=np.full(n, np.inf),
                           ttc_time_idx=np.full(n, np.inf), comfort_tests=np.ones((n, 6), bool),
                           multiple_lanes=empty, non_drivable=empty, oncoming=empty,
                           contacts=[[] for _ in range(n)], ttc_hits=[[] for _ in range(n)])


def test_paired_aggregation_by_hand():
    reference = _metrics([1.0], [1.0], [10.0])
    candidates = _metrics([1, 1, 0.5, 1], [1, 1, 1, 0], [4.0, 12.0, 3.0, 20.0], ttc=[1, 0, 1, 1])
    out = paired_scores(reference, candidates)
    # masked progress: 4, 12, 1.5, 0 against the reference's 10: EP = 4/10, 12/12, 1.5/10, 0/10
    np.testing.assert_allclose(out["ep"], [0.4, 1.0, 0.15, 0.0], atol=1e-15)
    np.testing.assert_allclose(out["reference_ep"], [1.0, 10 / 12, 1.0, 1.0], atol=1e-15)
    # PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12
    np.testing.assert_allclose(out["pdms"], [(2 + 5 + 2) / 12, (5 + 0 + 2) / 12, 0.5 * (0.75 + 5 + 2) / 12, 0.0],
                               atol=1e-15)
    # best masked progress <= 5 m: EP 1, except 0 where NC * DAC = 0
    low = paired_scores(_metrics([1.0], [1.0], [3.0]), _metrics([1, 0], [1, 1], [4.0, 4.5]))
    assert low["ep"].tolist() == [1.0, 0.0] and low["reference_ep"].tolist() == [1.0, 1.0]


def test_batch_aggregation_normalises_over_all_proposals():
    ep, pdms = batch_scores(_metrics([1, 1, 0], [1, 1, 1], [5.0, 20.0, 30.0]), threshold=0.1)
    np.testing.assert_allclose(ep, [0.25, 1.0, 0.0])
    np.testing.assert_allclose(pdms, [(1.25 + 7) / 12, 1.0, 0.0])


def test_score_shapes_and_bad_input():
    sample = straight_road(10.0)
    plans = np.stack([constant_velocity_trajectory(sample)] * 3)
    out = score(sample, plans)
    assert set(out) == set(SCORE_KEYS) and all(v.shape == (3,) for v in out.values())
    assert score(sample, np.zeros((0, 8, 3)))["pdms"].shape == (0,)
    with pytest.raises(ValueError, match=r"synthetic\|straight.*shape \(N, 8, 3\), got \(3, 8, 2\)"):
        score(sample, plans[..., :2])
    with pytest.raises(ValueError, match="finite"):
        score(sample, np.full((1, 8, 3), np.nan))
    no_route = dataclasses.replace(sample, map=dataclasses.replace(sample.map, route=np.zeros((0, 2), np.float32)))
    with pytest.raises(DataError, match="field 'map.route'"):
        score(no_route, plans)


def test_sample_scene_frame_and_map_radius():
    sample = straight_road(10.0, (ObjectSpec(20.0, 3.5, vx=4.0),))
    far = MapPolygon("far", "ROADBLOCK", np.array([[300, 0], [310, 0], [310, 5], [300, 5]], np.float32))
    sample.map.polygons.append(far)
    # an ego heading 90 deg in the sample frame: its (0, 10) velocity is 10 m/s forward in the body frame
    sample.ego_history[-1, 2:5] = [np.pi / 2, 0.0, 10.0]
    scene = scene_from_sample(sample)
    np.testing.assert_allclose(scene.ego_state[[C.VX, C.VY]], [10.0, 0.0], atol=1e-6)
    assert "far" not in scene.areas.ids and "roadblock" in scene.areas.ids  # 100 m from the ego centre
    assert scene.objects.frames >= 50 and scene.objects.stopped.tolist() == [False]


def test_constant_velocity_plan():
    sample = straight_road(0.0)
    sample.ego_history[-1, 3:5] = [3.0, 4.0]  # |v| = 5 m/s
    np.testing.assert_allclose(constant_velocity_trajectory(sample)[:, 0], 2.5 * np.arange(1, 9))


def test_pdm_closed_on_an_empty_road_and_behind_a_parked_car():
    # Free road, 15 m/s limit, ego at 10 m/s: IDM accelerates by at most 1.5 m/s^2, so the best proposal
    # covers between 40 - 0.015 m (the first-step brake quirk) and 40 + 1.5 * 16 / 2 = 52 m, on y = 0.
    plan = pdm_closed_trajectory(straight_road(10.0, speed_limit=15.0))
    assert 45.0 < plan[-1, 0] < 52.0 and np.all(np.diff(plan[:, 0]) > 0) and np.abs(plan[:, 1]).max() < 1e-6
    # A parked car at x = 40 (rear 37.75): PDM-Closed stops with its front bumper behind the car's rear.
    scorer = Scorer()
    prepared = scorer.prepare(straight_road(10.0, (ObjectSpec(40.0, 0.0),), speed_limit=15.0))
    assert prepared.reference_metrics.nc[0] == 1.0
    assert prepared.reference_states[0, -1, C.X] + 4.049 < 37.75


def test_pdm_closed_forecast():
    sample = straight_road(10.0, (ObjectSpec(2.0, 0.0), ObjectSpec(30.0, 3.5, vx=10.0), ObjectSpec(150.0, 0.0)))
    forecast = forecast_objects(scene_from_sample(sample))
    # the car overlapping the ego at t0 is ignored, the one 150 m away (> 100 m from the ego centre) dropped
    assert forecast.tokens == ["obj_0", "obj_1"] and forecast.ignored.tolist() == [True, False]
    # constant velocity at 0.2 s resolution: frames 2 and 3 both show t = 0.2 s (x = 32)
    np.testing.assert_allclose(forecast.poses[1, [1, 2, 3, 50], 0], [30.0, 32.0, 32.0, 80.0], atol=1e-5)


def _junction(x0: float, red: bool = True, on_route: bool = True, x1: float = 60.0):
    """straight_road at 10 m/s (limit 15) with a lane connector over lane 0 from x0 to x1, its light red or not."""
    sample = straight_road(10.0, speed_limit=15.0)
    ring = np.array([[x0, -1.75], [x1, -1.75], [x1, 1.75], [x0, 1.75], [x0, -1.75]], np.float32)
    sample.map.polygons.append(MapPolygon("junction", "LANE_CONNECTOR", ring))
    if on_route:
        sample.map.route_lane_ids.append("junction")
    sample.map.red_lights = ["junction"] if red else []
    return sample


def test_pdm_closed_stops_at_a_red_light_on_its_route():
    front = EgoParams().rear_axle_to_center + EgoParams().length / 2  # rear axle -> front bumper
    stopped = Scorer().prepare(_junction(40.0))
    final = stopped.reference_states[0, -1]
    # IDM towards a static obstacle whose near edge is x = 40: the front bumper ends short of it, braking
    # (from 10 m/s to under half of that; IDM comes to rest only after the 4 s)
    assert 30.0 < final[C.X] + front < 40.0 and final[C.VX] < 5.0
    # a second red connector, in the other lane and with a ring of another length, changes nothing in lane 0
    both = _junction(40.0)
    both.map.polygons.append(MapPolygon("left", "LANE_CONNECTOR", np.array([[40, 2], [60, 2], [50, 5]], np.float32)))
    both.map.route_lane_ids.append("left")
    both.map.red_lights.append("left")
    np.testing.assert_array_equal(Scorer().prepare(both).reference_states, stopped.reference_states)
    # a green light, or a red one off the route, is no obstacle: as on the free road (45 ... 52 m)
    for free in (_junction(40.0, red=False), _junction(40.0, on_route=False)):
        assert Scorer().prepare(free).reference_states[0, -1, C.X] > 45.0
    # the ego already wholly inside the red connector clears it; one whose nose is over the line stops hard
    assert Scorer().prepare(_junction(-10.0)).reference_states[0, -1, C.X] > 45.0
    # (the IDM reference brakes at its limit: it comes to rest within 10^2 / (2 * 3) m, plus the first step)
    nose_over = Scorer().prepare(_junction(3.0)).reference_poses[:, 0]
    assert nose_over[-1] < 10.0 ** 2 / (2 * C.IDM_DECEL_MAX) + 1.0 and nose_over[-1] - nose_over[-5] < 0.05


def test_a_red_light_moves_the_progress_reference_only():
    # Driving through the red light is not a collision (NAVSIM's scorer skips red lights) and, with PDM-Closed
    # stopped short of it, a constant-velocity plan makes all the progress there is: EP 1 instead of < 1.
    red, green = _junction(40.0), _junction(40.0, red=False)
    plan = constant_velocity_trajectory(red)[None]
    with_red, with_green = score(red, plan), score(green, plan)
    for k in ("nc", "dac", "ttc", "c"):
        assert with_red[k][0] == with_green[k][0] == 1.0, k
    assert with_red["ep"][0] == 1.0 and with_green["ep"][0] < 0.95
    scorer = Scorer()  # the same sample key with other lights is another scene, not the cached one
    assert scorer.prepare(red) is not scorer.prepare(green)


def test_scorer_cache_and_pickling():
    sample = busy_road(3)
    scorer = Scorer(PDMSConfig(scene_cache_size=2))
    plans = np.stack([constant_velocity_trajectory(sample), np.zeros((8, 3))])
    first = scorer.score(sample, plans)
    assert scorer.prepare(sample) is scorer.prepare(sample)
    moved = dataclasses.replace(sample, agents=dataclasses.replace(sample.agents, states=sample.agents.states + 1))
    assert scorer.prepare(moved) is not scorer.prepare(sample)
    scorer.prepare(busy_road(4))
    assert len(scorer._cache) == 2  # bounded
    clone = pickle.loads(pickle.dumps(scorer))
    assert clone.cfg == scorer.cfg and len(clone._cache) == 0
    again = clone.score(sample, plans)
    for k in SCORE_KEYS:
        np.testing.assert_array_equal(first[k], again[k])


def _items(n):
    rng = np.random.default_rng(0)
    items = []
    for i in range(n):
        sample = busy_road(10 + i % 3)  # scenes repeat, as RL groups do
        base = constant_velocity_trajectory(sample)
        plans = np.repeat(base[None], 4, 0)
        plans[:, :, 0] *= rng.uniform(0.5, 1.2, (4, 1))
        plans[:, :, 1] += rng.normal(0, 0.6, (4, 1)) * np.linspace(0, 1, 8)
        items.append((sample, plans))
    return items


def test_score_batch_and_score_many_equal_scoring_one_by_one():
    items = _items(5)
    scorer = Scorer()
    single = [scorer.score(s, t) for s, t in items]
    batched = Scorer().score_batch(items)
    parallel = score_many(items, processes=2)
    for a, b, c in zip(single, batched, parallel):
        for k in SCORE_KEYS:
            np.testing.assert_array_equal(a[k], b[k])
            np.testing.assert_array_equal(a[k], c[k])


def test_starting_lane_speed_limit():
    from pipeline.pdms.pdm_closed import starting_lane_speed_limit
    from pipeline.scene import EgoParams

    sample = straight_road(10.0, lanes=2)
    sample.map.lanes[0].speed_limit, sample.map.lanes[1].speed_limit = 13.0, 20.0
    ego = EgoParams()
    assert starting_lane_speed_limit(sample.map, np.array([0.0, 0.0, 0.0]), ego) == 13.0
    assert starting_lane_speed_limit(sample.map, np.array([0.0, 3.5, 0.0]), ego) == 20.0
    # off every lane: the on-route lane polygon nearest the footprint
    assert starting_lane_speed_limit(sample.map, np.array([0.0, 9.0, 0.0]), ego) == 20.0
    sample.map.route_lane_ids = []
    assert starting_lane_speed_limit(sample.map, np.array([0.0, 0.0, 0.0]), ego) is None
