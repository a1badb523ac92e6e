"""Plan -> reference states -> LQR + bicycle rollout, against slow reference implementations and hand values."""

from __future__ import annotations

import numpy as np

from pipeline.pdms import constants as C
from pipeline.pdms.simulation import _CURVATURE_WEIGHTS, fit_speed_and_curvature, lateral_command, simulate
from pipeline.pdms.trajectory import constant_velocity_plan, plan_to_reference

WHEEL_BASE = 3.089


def _lateral_by_matrix_product(state, speeds, curvatures, dt=C.DT, wheel_base=WHEEL_BASE):
    """NAVSIM's form: compose the 10 per-step 3x3 affine maps, then the one-step LQR (navsim_pdms.md §4.2)."""
    a, b, g = np.eye(3), np.zeros(3), np.zeros(3)
    for v, k in zip(speeds, curvatures):
        step = np.eye(3)
        step[0, 1] = v * dt
        step[1, 2] = v * dt / wheel_base
        a, b, g = step @ a, step @ b + np.array([0, 0, dt]), step @ g + np.array([0, -v * k * dt, 0])
    e = a @ state + g
    e[1:] = np.arctan2(np.sin(e[1:]), np.cos(e[1:]))
    q = np.diag(C.Q_LATERAL)
    return -(b @ q @ e) / (b @ q @ b + C.R_LATERAL)


def test_lateral_closed_form_equals_matrix_product():
    rng = np.random.default_rng(0)
    n = 200
    state = rng.normal(0, [1.0, 0.3, 0.2], (n, 3))
    v, accel = rng.uniform(0, 25, n), rng.uniform(-4, 3, n)
    kappa_window = rng.normal(0, 0.05, (n, C.TRACKING_HORIZON))
    sums = (kappa_window @ _CURVATURE_WEIGHTS).T
    got = lateral_command(state[:, 0], state[:, 1], state[:, 2], v, accel * C.DT, sums, WHEEL_BASE, C.DT)
    speeds = v[:, None] + accel[:, None] * C.DT * np.arange(C.TRACKING_HORIZON)
    expected = [_lateral_by_matrix_product(state[i], speeds[i], kappa_window[i]) for i in range(n)]
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)


def _speed_fit_by_least_squares(poses, dt=C.DT):
    """NAVSIM's explicit formulation: A (2m x m) with headings, pinv of A'A + lambda R'R (§4.1)."""
    d = np.diff(poses, axis=0)
    m = len(d)
    a = np.zeros((2 * m, m))
    for k in range(m):
        direction = np.array([np.cos(poses[k, 2]), np.sin(poses[k, 2])])
        a[2 * k:2 * k + 2, 0] = direction * dt
        a[2 * k:2 * k + 2, 1:k + 1] = direction[:, None] * dt**2
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] = np.eye(m - 2)
    band[:, :-1] = -np.eye(m - 2)  # as nuPlan: assignment, not addition
    r = np.hstack([np.zeros((m - 2, 1)), band])
    x = np.linalg.pinv(a.T @ a + C.JERK_PENALTY * r.T @ r) @ a.T @ d[:, :2].reshape(-1)
    return x[0] + np.concatenate([[0.0], np.cumsum(x[1:] * dt)])


def test_speed_fit_equals_explicit_least_squares():
    rng = np.random.default_rng(1)
    for _ in range(5):
        heading = np.cumsum(rng.normal(0, 0.03, C.NUM_STATES))
        speed = np.clip(8 + np.cumsum(rng.normal(0, 0.2, C.NUM_STATES)), 0, None)
        xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], -1) * speed[:, None] * C.DT, axis=0)
        poses = np.column_stack([xy, heading])
        got, _ = fit_speed_and_curvature(poses[None])
        np.testing.assert_allclose(got[0], _speed_fit_by_least_squares(poses), atol=1e-8)


def test_straight_constant_speed_is_tracked_exactly():
    # A 10 m/s straight plan from a 10 m/s start: the fits give v = 10, kappa = 0, every command 0,
    # so the rollout is x = 10 t, y = heading = 0 to rounding.
    plan = constant_velocity_plan(10.0)[None]
    ego = np.zeros(11)
    ego[C.VX] = 10.0
    reference = plan_to_reference(plan, ego[:3])
    np.testing.assert_allclose(reference[0, :, 0], np.arange(41) * 1.0, atol=1e-9)
    out = simulate(reference, ego, WHEEL_BASE)[0]
    np.testing.assert_allclose(out[:, C.X], np.arange(41) * 1.0, atol=1e-8)
    assert np.all(out[:, C.Y] == 0.0) and np.all(out[:, C.HEADING] == 0.0)
    np.testing.assert_allclose(out[:, C.VX], 10.0, atol=1e-9)


def test_reference_composition_and_hold():
    # Origin at (100, 50) heading 90 deg: a plan point 1 m ahead, 2 m left lands at (98, 51).
    plan = np.zeros((1, 2, 3))
    plan[0, :, :] = [[1.0, 2.0, 0.1], [2.0, 2.0, 0.2]]  # two poses at 0.5 s and 1.0 s: a 1 s plan
    ref = plan_to_reference(plan, np.array([100.0, 50.0, np.pi / 2]))
    np.testing.assert_allclose(ref[0, 5], [98.0, 51.0, np.pi / 2 + 0.1], atol=1e-12)
    # t = 0.2 s: 40 % of the way from the origin (t = 0) to the first pose (t = 0.5 s)
    np.testing.assert_allclose(ref[0, 2], [99.2, 50.4, np.pi / 2 + 0.04], atol=1e-12)
    # past the plan's end (1 s) the last pose is held
    np.testing.assert_allclose(ref[0, 10:], np.repeat([[98.0, 52.0, np.pi / 2 + 0.2]], 31, axis=0), atol=1e-12)


def test_microsecond_truncation():
    # With t0 = 1 612 473 258 080 419 us, (t0 * 1e-6 + 0.5) * 1e6 truncates to t0 + 499 999 us and the
    # 0.1 s query to t0 + 99 999 us: the 0.1 s sample sits at 99 999 / 499 999 of the first segment.
    plan = constant_velocity_plan(10.0)[None]
    t0 = 1612473258080419
    ref = plan_to_reference(plan, np.zeros(3), t0)
    assert abs(ref[0, 1, 0] - 5.0 * 99999 / 499999) < 1e-12
    assert abs(plan_to_reference(plan, np.zeros(3), 0)[0, 1, 0] - 1.0) < 1e-12


def test_stopping_controller_brings_a_slow_ego_to_rest():
    # 0.15 m/s toward a stand-still plan: both speeds <= 0.2 m/s, so a = -0.5 (v - v_ref), steering rate 0.
    ego = np.zeros(11)
    ego[C.VX] = 0.15
    out = simulate(plan_to_reference(np.zeros((1, 8, 3)), ego[:3]), ego, WHEEL_BASE)[0]
    assert np.all(out[:, C.STEERING] == 0.0)
    assert np.all(np.diff(out[:, C.VX]) <= 0) and out[-1, C.VX] < 0.15
    # first step: v_ref = 0, command -0.5 * 0.15 = -0.075 m/s^2, after the 0.2 s lag 0.1 / 0.3 of it
    np.testing.assert_allclose(out[1, C.AX], -0.025, atol=1e-12)
