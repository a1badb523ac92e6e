"""Batched LQR tracking + kinematic bicycle rollout: 41 reference poses -> 41 simulated states (§4).

NAVSIM (after nuPlan) fits a speed and a curvature profile to each reference once, by regularised least
squares, then for 40 steps of 0.1 s computes an acceleration (one-step LQR on speed 1 s ahead, or a P
controller when stopping) and a steering rate (one-step LQR on the lateral error 10 steps ahead, with the
lateral dynamics linearised along the speed the acceleration implies), and propagates a kinematic bicycle
with first-order lags on both commands. States are PDM's 11-vector at the rear axle (constants.X ...).

Two computations take a closed form here, each the same map as NAVSIM's up to rounding (the tests compare
them with NAVSIM's explicit forms): the speed fit's normal matrix does not depend on the headings
(cos^2 + sin^2 = 1), so its solution is one constant matrix applied to the displacements; and the 10-step
lateral composition, a product of unit upper-triangular 3x3 matrices in NAVSIM, reduces to sums over the
horizon, quadratics in the current speed and acceleration.
"""

from __future__ import annotations

import functools

import numpy as np

from pipeline.pdms import constants as C
from pipeline.pdms.geometry import normalize_angle, principal_value

# The bicycle model integrates over the simulation step as nuPlan's TimePoint holds it: integer microseconds.
_STEP_S = int(C.DT * 1e6) * 1e-6


def _profile(initial: np.ndarray, derivatives: np.ndarray, dt: float) -> np.ndarray:
    """initial (B,), derivatives (B, K) -> (B, K + 1) integrated profile (nuPlan's cumulative-sum form)."""
    cumsum = np.cumsum(derivatives * dt, axis=-1)
    return initial[:, None] + np.pad(cumsum, [(0, 0), (1, 0)])


@functools.cache
def _fit_operators(m: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant parts of the two least-squares fits of §4.1 for m displacements.

    Speed: displacement k = dir(h_k) (dt v0 + dt^2 sum_{j<k} a_j), i.e. row weights w(k) = [dt, dt^2 (j <= k)]
    on both of its x and y rows. As cos^2 + sin^2 = 1, A'A = sum_k w(k) w(k)' does not depend on the
    headings, and A'y = sum_k w(k) p_k with p_k the displacement projected on dir(h_k); so the solution is
    G p for a constant G. Curvature: A = diag(v) T with T[k] = [dt, dt^2 (1 <= j <= k)].
    """
    w = np.zeros((m, m))  # w[k, j]: column 0 <-> v0 (or k0), column j >= 1 <-> a_{j-1} (or dk_{j-1})
    w[:, 0] = dt
    w[:, 1:] = np.where(np.arange(1, m)[None, :] <= np.arange(m)[:, None], dt**2, 0.0)
    # nuPlan's "banded difference matrix" assigns -I over +I, which keeps the superdiagonal only in the last
    # row: the jerk penalty is in effect a ridge on the accelerations. Reproduced as the definition.
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] = np.eye(m - 2)
    band[:, :-1] = -np.eye(m - 2)
    r = np.hstack([np.zeros((m - 2, 1)), band])
    speed_operator = np.linalg.solve(w.T @ w + C.JERK_PENALTY * (r.T @ r), w.T)  # (m, m): x = G p
    return speed_operator, w


def fit_speed_and_curvature(poses: np.ndarray, dt: float = C.DT) -> tuple[np.ndarray, np.ndarray]:
    """poses (B, m+1, 3) -> speed and curvature profiles, each (B, m), by NAVSIM's regularised fits (§4.1)."""
    displacement = np.diff(poses, axis=1)
    b, m, _ = displacement.shape
    speed_operator, w = _fit_operators(m, dt)
    heading = poses[:, :-1, 2]
    projected = np.cos(heading) * displacement[..., 0] + np.sin(heading) * displacement[..., 1]
    x = projected @ speed_operator.T
    speed = _profile(x[:, 0], x[:, 1:], dt)

    # curvature: heading_change_k = v_k dt (k0 + dt sum_{j<k} dk_j), curvature-rate penalised
    y = normalize_angle(displacement[..., 2])
    a = speed[:, :, None] * w[None]  # (B, m, m)
    a_t = a.transpose(0, 2, 1)
    q = C.CURVATURE_RATE_PENALTY * np.eye(m)
    q[0, 0] = C.INITIAL_CURVATURE_PENALTY
    x = np.linalg.solve(a_t @ a + q, (a_t @ y[..., None]))[..., 0]
    curvature = _profile(x[:, 0], x[:, 1:], dt)
    return speed, curvature


def _horizon_constants(n: int) -> dict[str, float]:
    """Integer sums over the lateral LQR horizon k = 0..n-1 (pairs j < k), for the closed form below."""
    k = np.arange(n)
    j, kk = np.triu_indices(n, k=1)  # all pairs j < k
    return {"S1": k.sum(), "S2": (k * k).sum(), "P0": len(j), "P1": (j + kk).sum(), "P2": (j * kk).sum(),
            "Q0": j.sum(), "Q1": (j * (j + kk)).sum(), "Q2": (j * j * kk).sum()}


def _curvature_weights(n: int) -> np.ndarray:
    """(n, 5) weights turning a curvature window kappa_k into the five sums the closed form needs."""
    k = np.arange(n)
    after = np.array([np.arange(i + 1, n).sum() for i in range(n)])  # sum of the k' > k
    return np.stack([np.ones(n), k, n - 1 - k, after + k * (n - 1 - k), k * after], axis=1).astype(np.float64)


_H = _horizon_constants(C.TRACKING_HORIZON)
_CURVATURE_WEIGHTS = _curvature_weights(C.TRACKING_HORIZON)


def lateral_command(lateral: np.ndarray, heading: np.ndarray, steer: np.ndarray, v: np.ndarray, c: np.ndarray,
                    kappa: tuple[np.ndarray, ...], wheel_base: float | np.ndarray, dt: float) -> np.ndarray:
    """One-step lateral LQR (§4.2) -> steering-rate command (B,).

    (lateral, heading, steer): lateral error, heading error, steering angle, each (B,). The horizon's
    speeds are v_k = v + c k (c = acceleration * dt) and kappa = five (B,) sums over the curvature window
    (_CURVATURE_WEIGHTS). Per step k: e_lat += v_k dt e_head; e_head += v_k dt / L steer - v_k kappa_k dt;
    steer += dt u, composed over the horizon with u held; every term of that product is a sum over k or over
    pairs j < k of products of v_k, so it is a quadratic in (v, c).
    """
    n = C.TRACKING_HORIZON
    k0, k1, k2, k3, k4 = kappa
    vv, vc, cc = v * v, v * c, c * c
    sum_v = n * v + c * _H["S1"]
    sum_vv = vv * _H["P0"] + vc * _H["P1"] + cc * _H["P2"]  # sum over pairs j < k of v_j v_k
    sum_vk = k0 * v + k1 * c  # sum_k v_k kappa_k
    sum_vvk = vv * k2 + vc * k3 + cc * k4  # sum over j < k of v_k v_j kappa_j
    lat_free = lateral + heading * (dt * sum_v) + steer * (dt * dt / wheel_base) * sum_vv - (dt * dt) * sum_vvk
    head_free = heading + steer * (dt / wheel_base) * sum_v - dt * sum_vk
    head_gain = (dt * dt / wheel_base) * (v * _H["S1"] + c * _H["S2"])
    lat_gain = (dt**3 / wheel_base) * (vv * _H["Q0"] + vc * _H["Q1"] + cc * _H["Q2"])

    head_free = np.arctan2(np.sin(head_free), np.cos(head_free))
    q_lat, q_head, _ = C.Q_LATERAL  # the steering error has weight 0 (its wrap is then irrelevant)
    inverse = -1.0 / (lat_gain * q_lat * lat_gain + head_gain * q_head * head_gain + C.R_LATERAL)
    return inverse * (lat_gain * q_lat * lat_free + head_gain * q_head * head_free)


def simulate(reference: np.ndarray, initial_state: np.ndarray, wheel_base: float | np.ndarray) -> np.ndarray:
    """reference (B, 41, 3) poses; initial_state (11,) or (B, 11); wheel_base scalar or (B,)
    -> simulated states (B, 41, 11). Rollouts are independent: batching several scenes is allowed.

    State 0 is the initial state as given (velocity, acceleration and a_y as logged; steering 0). Step i
    tracks reference pose i, the speed 10 steps ahead and the curvature over those 10 steps (§4.2), then
    the bicycle propagates with first-order lags on both commands (§4.3). Positions are carried as complex
    numbers x + iy (one operation moves both; the lateral error is the imaginary part of the offset turned
    into the reference's frame).
    """
    reference = np.asarray(reference, np.float64)
    b, t, _ = reference.shape
    steps = t - 1
    dt, step_s = C.DT, _STEP_S
    L = np.broadcast_to(np.asarray(wheel_base, np.float64), (b,))
    speed, curvature = fit_speed_and_curvature(reference, dt)
    ahead = np.minimum(np.arange(steps) + C.TRACKING_HORIZON, steps - 1)
    v_ref = speed[:, ahead].T.copy()  # per step: (B,)
    window = np.minimum(np.arange(steps)[:, None] + np.arange(C.TRACKING_HORIZON)[None], ahead[:, None])
    kappa = (curvature[:, window] @ _CURVATURE_WEIGHTS).transpose(1, 2, 0).copy()  # (steps, 5, B)
    ref_pos = (reference[:, :steps, 0] + 1j * reference[:, :steps, 1]).T.copy()
    ref_h = reference[:, :steps, 2].T.copy()
    ref_turn = np.exp(-1j * ref_h)  # into the reference pose's frame
    may_stop = (v_ref <= C.STOPPING_VELOCITY).any(axis=1)

    horizon_s = C.TRACKING_HORIZON * dt
    lqr_gain = -1.0 / (horizon_s * C.Q_LONGITUDINAL * horizon_s + C.R_LONGITUDINAL) * horizon_s * C.Q_LONGITUDINAL
    accel_lag = step_s / (step_s + C.ACCEL_TIME_CONSTANT)
    steer_lag = step_s / (step_s + C.STEERING_TIME_CONSTANT)
    step_over_l = step_s / L

    s0 = np.broadcast_to(np.asarray(initial_state, np.float64), (b, C.STATE_SIZE))
    pos = s0[:, C.X] + 1j * s0[:, C.Y]
    h, v, a, steer, yaw_rate = (s0[:, i].copy() for i in (C.HEADING, C.VX, C.AX, C.STEERING, C.YAW_RATE))
    rows: dict[int, list] = {i: [] for i in (C.HEADING, C.VX, C.AX, C.STEERING, C.STEERING_RATE, C.YAW_RATE,
                                             C.YAW_ACCEL)}
    positions = []
    for i in range(steps):
        # tracker (§4.2)
        lateral = ((pos - ref_pos[i]) * ref_turn[i]).imag
        heading_error = h - ref_h[i]
        heading_error = np.arctan2(np.sin(heading_error), np.cos(heading_error))
        error = v - v_ref[i]
        accel_cmd = lqr_gain * error
        rate_cmd = lateral_command(lateral, heading_error, steer, v, accel_cmd * dt, kappa[i], L, dt)
        if may_stop[i]:
            stop = (v_ref[i] <= C.STOPPING_VELOCITY) & (v <= C.STOPPING_VELOCITY)
            accel_cmd = np.where(stop, -C.STOPPING_GAIN * error, accel_cmd)
            rate_cmd = np.where(stop, 0.0, rate_cmd)
        # bicycle (§4.3): derivatives from the old speed, heading and steering angle. The lagged steering
        # moves by steer_lag * dt * rate, so its rate is steer_lag * rate.
        new_a = accel_lag * (accel_cmd - a) + a
        steer_rate = steer_lag * rate_cmd
        pos = pos + (v * step_s) * np.exp(1j * h)
        h = principal_value(h + v * np.tan(steer) * step_over_l)
        v = v + new_a * step_s
        steer = np.minimum(np.maximum(steer + steer_rate * step_s, -C.MAX_STEERING_ANGLE), C.MAX_STEERING_ANGLE)
        new_yaw_rate = v * np.tan(steer) / L
        positions.append(pos)
        for key, value in ((C.HEADING, h), (C.VX, v), (C.AX, new_a), (C.STEERING, steer),
                           (C.STEERING_RATE, steer_rate), (C.YAW_RATE, new_yaw_rate),
                           (C.YAW_ACCEL, (new_yaw_rate - yaw_rate) / step_s)):
            rows[key].append(value)
        a, yaw_rate = new_a, new_yaw_rate

    out = np.zeros((b, t, C.STATE_SIZE))
    out[:, 0] = s0
    path = np.stack(positions, axis=1)
    out[:, 1:, C.X], out[:, 1:, C.Y] = path.real, path.imag
    for index, values in rows.items():
        out[:, 1:, index] = np.stack(values, axis=1)
    return out
