"""Cluster-bootstrap intervals (pipeline.evaluation.bootstrap)."""

import numpy as np
import pytest

from pipeline.evaluation.bootstrap import cluster_bootstrap_mean


def test_constant_values_give_a_point_interval():
    iv = cluster_bootstrap_mean([0.3] * 7, list("aabbccd"), resamples=200)
    assert (iv.mean, iv.low, iv.high, iv.clusters) == pytest.approx((0.3, 0.3, 0.3, 4))


def test_two_clusters_hand_case():
    # Cluster a: one scene at 0; cluster b: three at 1. A resample of two clusters is (a, a) -> 0 with
    # probability 1/4, (b, b) -> 1 with 1/4, one of each -> 3/4 with 1/2; the 95% interval spans [0, 1].
    iv = cluster_bootstrap_mean([0.0, 1.0, 1.0, 1.0], ["a", "b", "b", "b"], resamples=4000, seed=1)
    assert iv.mean == pytest.approx(0.75)
    assert (iv.low, iv.high) == (0.0, 1.0)


def test_independent_scenes_match_the_normal_interval():
    x = np.random.default_rng(0).normal(size=400)
    iv = cluster_bootstrap_mean(x, [str(i) for i in range(400)], resamples=4000)
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x))
    assert (iv.high - iv.low) / 2 == pytest.approx(half, rel=0.1)
    assert (iv.low + iv.high) / 2 == pytest.approx(x.mean(), abs=0.2 * half)


def test_repeating_each_scene_inside_its_cluster_changes_nothing():
    # Twenty frames of one ego are one piece of evidence: a scene-level bootstrap would shrink the interval
    # by sqrt(20), the cluster bootstrap keeps it exactly.
    x = np.random.default_rng(2).normal(size=50)
    once = cluster_bootstrap_mean(x, [f"e{i}" for i in range(50)], resamples=500, seed=3)
    repeated = cluster_bootstrap_mean(np.repeat(x, 20), [f"e{i}" for i in range(50) for _ in range(20)],
                                      resamples=500, seed=3)
    assert (repeated.mean, repeated.low, repeated.high) == pytest.approx((once.mean, once.low, once.high))


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="as many values as cluster labels"):
        cluster_bootstrap_mean([1.0, 2.0], ["a"], resamples=10)
    with pytest.raises(ValueError, match="as many values"):
        cluster_bootstrap_mean([], [], resamples=10)
    with pytest.raises(ValueError, match="resamples"):
        cluster_bootstrap_mean([1.0], ["a"], resamples=0)
    with pytest.raises(ValueError, match="confidence"):
        cluster_bootstrap_mean([1.0], ["a"], resamples=10, confidence=1.0)
