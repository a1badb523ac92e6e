"""NAVSIM v1.1 PDM Score constants (section numbers refer to ../shared/reference/navsim_pdms.md).

These define the metric; they are not settings. Changing one changes what "PDMS" means.
"""

from __future__ import annotations

import numpy as np

# §2 sampling: 41 simulated states at 10 Hz (t = 0 ... 4 s); agent plans are 8 poses at 0.5 s.
DT = 0.1
NUM_STEPS = 40
NUM_STATES = NUM_STEPS + 1
PLAN_INTERVAL_S = 0.5
OBSERVATION_FRAMES = 51  # 5 s of ground truth: TTC looks at frame t + 9 for t <= 40

# §3 state vector (PDM's StateIndex)
X, Y, HEADING, VX, VY, AX, AY, STEERING, STEERING_RATE, YAW_RATE, YAW_ACCEL = range(11)
STATE_SIZE = 11

# §4 LQR tracker (nuPlan lqr_tracker.yaml) and kinematic bicycle
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
Q_LONGITUDINAL = 10.0
R_LONGITUDINAL = 1.0
Q_LATERAL = np.array([1.0, 10.0, 0.0])
R_LATERAL = 1.0
TRACKING_HORIZON = 10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2
MAX_STEERING_ANGLE = np.pi / 3
ACCEL_TIME_CONSTANT = 0.2
STEERING_TIME_CONSTANT = 0.05

# §7 / §11 collisions and TTC
STOPPED_TRACK_SPEED = 5e-2  # is_track_stopped / STOPPED_EGO threshold
TTC_STOPPED_EGO_SPEED = 5e-3  # TTC skips hits while the ego is slower than this
TTC_PROJECTION_STEPS = (0, 3, 6, 9)  # footprint projected 0, 0.3, 0.6, 0.9 s ahead
AHEAD_ANGLE = np.deg2rad(30.0)
BEHIND_ANGLE = np.deg2rad(150.0)
NC_STATIC_OBJECT = 0.5  # at-fault collision with a static class

# §9 driving direction compliance
DDC_WINDOW_STEPS = 10  # int(1.0 s / 0.1 s): sums over 11 samples
DDC_COMPLIANCE_M = 2.0
DDC_VIOLATION_M = 6.0

# §1 aggregation
WEIGHT_EP, WEIGHT_TTC, WEIGHT_C, WEIGHT_DDC = 5.0, 5.0, 2.0, 0.0
PROGRESS_THRESHOLD_M = 5.0  # evaluation (default_scoring_parameters.yaml)
PDM_CLOSED_PROGRESS_THRESHOLD_M = 0.1  # PDMScorerConfig's dataclass default, which the planner's own scorer uses

# §12 comfort (nuPlan thresholds; strict bounds)
MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40
MAX_ABS_LAT_ACCEL = 4.89
MAX_ABS_JERK = 8.37
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_YAW_RATE = 0.95
COMFORT_TESTS = ("lon_accel", "lat_accel", "jerk_magnitude", "lon_jerk", "yaw_accel", "yaw_rate")

# §13 PDM-Closed
PDM_SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
PDM_FALLBACK_SPEED = 15.0
PDM_LATERAL_OFFSETS = (-1.0, 1.0)
IDM_MIN_GAP = 1.0
IDM_HEADWAY = 1.5
IDM_ACCEL_MAX = 1.5
IDM_DECEL_MAX = 3.0
IDM_EXPONENT = 10
PDM_LEAD_UPDATE_STEPS = 2
PDM_TRAJECTORY_STEPS = 50  # the planner's 5 s trajectory sets the driving-corridor length
PDM_FORECAST_STEP = 2  # forecast occupancy every 0.2 s
MAP_RADIUS_M = 100.0
PDM_MAX_OBJECTS = {"VEHICLE": 50, "PEDESTRIAN": 25, "BICYCLE": 10}
PDM_MAX_STATIC_OBJECTS = 50
