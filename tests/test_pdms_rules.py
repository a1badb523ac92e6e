"""One hand-built ego-frame Sample per PDMS rule, with the expected value worked out by hand.

Conventions used in the hand calculations: the Pacifica's rear axle is at x = 10 t for a 10 m/s straight
plan from a 10 m/s start (the tracker follows such a plan exactly, see test_pdms_simulation), its front
bumper 4.049 m ahead of the rear axle, its rear bumper 1.127 m behind, its sides 1.1485 m from the axis.
Objects are 4.5 x 2.0 m unless stated. Frame k is t = 0.1 k s.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.pdms import Scorer, constant_velocity_trajectory, score
from pipeline.pdms.comfort import ComfortFilters
from pipeline.pdms.metrics import evaluate
from pipeline.pdms.sample_scene import scene_from_sample
from pipeline.pdms.simulation import simulate
from pipeline.pdms.synthetic import ObjectSpec, straight_road
from pipeline.pdms.trajectory import constant_velocity_plan, plan_to_reference

CV10 = constant_velocity_plan(10.0)


def rollout(sample, plans, reference_plan=None):
    """Public scores of `plans` and the candidates' full metrics (types, times). With reference_plan, EP is
    normalised against that plan instead of PDM-Closed, so EP can be worked out by hand."""
    plans = np.asarray(plans, np.float64).reshape(-1, 8, 3)
    scorer = Scorer()
    scene = scene_from_sample(sample)
    if reference_plan is None:
        prepared = scorer.prepare(sample)
    else:
        prepared = scorer.prepare_scene(scene, plan_to_reference(reference_plan[None], scene.ego_state[:3])[0])
    scores = scorer.score_prepared(prepared, plans)
    states = simulate(plan_to_reference(plans, scene.ego_state[:3]), scene.ego_state, scene.ego.wheel_base)
    return scores, evaluate(scene, states, ComfortFilters())


def test_front_bumper_collision_is_at_fault():
    # Lead car centre x = 30 + 2 t (moving at its first frame), rear at 27.75 + 2 t. Ego front 4.049 + 10 t
    # reaches it when 8 t >= 23.701, t >= 2.963: first at step 30 (t = 2.9: 33.049 < 33.55). The lead's
    # centre is ahead (0 deg), ego and lead both move, the bumper segment FL-FR at x = 34.049 crosses the
    # lead's box [33.75, 38.25]: ACTIVE_FRONT, at fault -> NC 0, PDMS 0.
    scores, m = rollout(straight_road(10.0, (ObjectSpec(30.0, 0.0, vx=2.0),)), CV10)
    assert scores["nc"][0] == 0.0 and scores["pdms"][0] == 0.0
    assert m.collision_time_idx[0] == 30
    assert [(c["type"], c["at_fault"], c["time_idx"]) for c in m.contacts[0]] == [("ACTIVE_FRONT_COLLISION", True, 30)]


def test_being_rear_ended_is_not_at_fault_but_fails_ttc():
    # Follower centre -15 + 16 t, front -12.75 + 16 t; ego rear bumper 10 t - 1.127. Contact when
    # 6 t >= 11.623, t >= 1.937: step 20 (t = 1.9: 17.65 < 17.873). Then the follower's centre (17) is 3 m
    # behind the rear axle (20): 180 deg > 150 deg -> ACTIVE_REAR, not at fault -> NC 1.
    # TTC quirk: at step 11 the footprint moved 9 m ahead (rear bumper 18.873) meets the follower at
    # frame 20 (front 19.25), whose centre 17 is ahead of the *current* rear axle 11 -> TTC 0 at step 11
    # (at step 10 the +0.9 s projection, rear 17.873, still misses the follower's front 17.65).
    scores, m = rollout(straight_road(10.0, (ObjectSpec(-15.0, 0.0, vx=16.0),)), CV10, reference_plan=CV10)
    assert scores["nc"][0] == 1.0
    assert [(c["type"], c["at_fault"], c["time_idx"]) for c in m.contacts[0]] == [("ACTIVE_REAR_COLLISION", False, 20)]
    assert scores["ttc"][0] == 0.0 and m.ttc_time_idx[0] == 11
    assert [(h["time_idx"], h["projection_s"], h["decision"]) for h in m.ttc_hits[0]] == [(11, 0.9, "infraction_ahead")]
    # NC * DAC = 1, EP 1 (same progress as the reference), TTC 0, C 1: (5 + 0 + 2) / 12
    assert scores["pdms"][0] == pytest.approx(7 / 12, abs=1e-12)


def test_stopped_vehicle_is_at_fault():
    # Parked car (0 m/s at its first frame) centred at x = 25, rear 22.75: the ego front reaches it when
    # 10 t + 4.049 >= 22.75, t >= 1.870 -> step 19. STOPPED_TRACK -> at fault, a vehicle -> NC 0.
    scores, m = rollout(straight_road(10.0, (ObjectSpec(25.0, 0.0),)), CV10)
    assert scores["nc"][0] == 0.0
    assert [(c["type"], c["at_fault"], c["time_idx"]) for c in m.contacts[0]] == [
        ("STOPPED_TRACK_COLLISION", True, 19)]


def test_static_object_gives_half():
    # A 0.5 x 0.5 m cone at x = 25 (rear 24.75): contact when 10 t + 4.049 >= 24.75, t >= 2.070 -> step 21.
    # Static class -> stopped track, at fault, NC 0.5. With the same plan as reference both have masked
    # progress 0.5 * 40 m, so EP = 1; TTC 0 (cone ahead); C 1: PDMS = 0.5 * (5 + 0 + 2) / 12 = 7 / 24.
    cone = ObjectSpec(25.0, 0.0, type="TRAFFIC_CONE", length=0.5, width=0.5)
    scores, m = rollout(straight_road(10.0, (cone,)), CV10, reference_plan=CV10)
    assert scores["nc"][0] == 0.5 and scores["ttc"][0] == 0.0 and scores["ep"][0] == 1.0
    assert scores["pdms"][0] == pytest.approx(7 / 24, abs=1e-12)
    assert m.collision_time_idx[0] == 21


@pytest.mark.parametrize("top, dac", [(1.1485 - 0.01, 0.0), (1.1485 + 0.01, 1.0)])
def test_corner_just_outside_the_drivable_area(top, dac):
    # Driving straight along y = 0 keeps y and heading exactly 0, so the left corners sit at y = 1.1485.
    # A roadblock ending 1 cm below that leaves two corners off the drivable area at every step (DAC 0);
    # 1 cm above, all four are inside (DAC 1). Lane polygons never count for DAC.
    scores, m = rollout(straight_road(10.0, roadblock_y=(-1.75, top)), CV10)
    assert scores["dac"][0] == dac
    assert m.non_drivable[0].all() == (dac == 0.0) and m.non_drivable[0].any() == (dac == 0.0)
    if dac == 0.0:
        assert scores["pdms"][0] == 0.0


@pytest.mark.parametrize("lead_x, ttc", [(30.75, 0.0), (30.85, 1.0)])
def test_ttc_just_inside_and_just_past_0p9_s(lead_x, ttc):
    # Lead at 5 m/s, rear at lead_x - 2.25 + 5 t. At step t the footprint projected 0.9 s ahead has its
    # front at 10 t + 9 + 4.049 and meets the lead's frame t + 9 (rear lead_x + 2.25 + 5 t) when
    # 5 t >= lead_x - 10.799: for 30.75 first at t = 4.0 (overlap 4.9 cm) -> TTC 0 at step 40; for 30.85
    # never within the horizon (5.1 cm short at t = 4.0) -> TTC 1. No contact within 4 s: NC 1.
    scores, m = rollout(straight_road(10.0, (ObjectSpec(lead_x, 0.0, vx=5.0),)), CV10)
    assert scores["ttc"][0] == ttc and scores["nc"][0] == 1.0
    assert m.ttc_time_idx[0] == (40 if ttc == 0.0 else np.inf)


def test_collision_at_t0_counts():
    # A parked car centred 3 m ahead overlaps the ego box (x in [-1.127, 4.049]) already at t = 0. NAVSIM
    # has no t = 0 exclusion: stopped track, at fault, NC 0 at step 0 whatever the plan (here: brake).
    sample = straight_road(10.0, (ObjectSpec(3.0, 0.0),))
    scores, m = rollout(sample, np.zeros((1, 8, 3)))
    assert scores["nc"][0] == 0.0 and m.collision_time_idx[0] == 0


def test_collision_at_t0_of_a_stopped_ego_is_not_at_fault():
    # Same overlap with the ego standing still (speed 0 <= 0.05): STOPPED_EGO, not at fault, NC 1; the car
    # then joins the ignore list, and TTC skips every hit while the ego is slower than 5e-3 m/s.
    scores, m = rollout(straight_road(0.0, (ObjectSpec(3.0, 0.0),)), np.zeros((1, 8, 3)))
    assert scores["nc"][0] == 1.0 and scores["ttc"][0] == 1.0
    assert [(c["type"], c["at_fault"], c["time_idx"]) for c in m.contacts[0]] == [("STOPPED_EGO_COLLISION", False, 0)]


def test_progress_threshold_5m():
    # Ego at 1 m/s; the reference drives on at 1 m/s (4.0 m in 4 s), the candidate stops (< 4 m). The best
    # masked progress of the pair, 4.0 m, is <= 5 m, so EP = 1 for both: PDMS 1 for the stopping candidate.
    sample = straight_road(1.0)
    scores, _ = rollout(sample, np.zeros((1, 8, 3)), reference_plan=constant_velocity_plan(1.0))
    assert scores["progress_m"][0] < 4.0
    assert scores["ep"][0] == 1.0 and scores["pdms"][0] == 1.0
    # At 2 m/s the reference makes 8.0 m > 5 m: the stopping candidate gets EP = its progress / 8.0.
    scores, _ = rollout(straight_road(2.0), np.zeros((1, 8, 3)), reference_plan=constant_velocity_plan(2.0))
    assert scores["ep"][0] == pytest.approx(scores["progress_m"][0] / 8.0, rel=1e-9) and scores["ep"][0] < 0.5
    # Below the threshold a candidate with NC * DAC = 0 still gets EP 0 (parked car overlapping at t0).
    scores, _ = rollout(straight_road(1.0, (ObjectSpec(3.0, 0.0),)), np.zeros((1, 8, 3)),
                        reference_plan=constant_velocity_plan(1.0))
    assert scores["nc"][0] == 0.0 and scores["ep"][0] == 0.0


def test_standing_still_gets_low_ep_against_pdm_closed():
    # Empty 15 m/s road, ego at 10 m/s: PDM-Closed drives on (~50 m); stopping covers only the braking
    # distance (well under 15 m), while driving on at 10 m/s makes ~40 m.
    sample = straight_road(10.0, speed_limit=15.0)
    out = score(sample, np.stack([np.zeros((8, 3)), constant_velocity_trajectory(sample)]))
    assert out["ep"][0] < 0.3
    assert out["ep"][1] > 0.75
    assert out["pdms"][1] > out["pdms"][0]


def test_harsh_braking_fails_comfort_end_to_end():
    # From 20 m/s, a plan braking at 5 m/s^2 for the whole 4 s: the tracker follows within its lag, and the
    # one quadratic fitted over the 41 a_x samples sits well below -4.05 -> lon_accel fails, C 0. The same
    # plan at 1 m/s^2 passes all six tests. (A short hard stop would not: the whole-horizon fit averages it.)
    t = (np.arange(8) + 1) * 0.5
    plans = np.stack([np.stack([20 * t - d * t**2 / 2, np.zeros(8), np.zeros(8)], -1) for d in (5.0, 1.0)])
    scores, m = rollout(straight_road(20.0), plans, reference_plan=constant_velocity_plan(20.0))
    assert scores["c"].tolist() == [0.0, 1.0]
    assert m.comfort_tests[0].tolist() == [False, True, True, True, True, True]
