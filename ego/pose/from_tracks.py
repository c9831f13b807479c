"""Relative pose of two cameras from the pedestrians both see: the estimator (ego/pose/track_estimator.py, pure
functions of arrays over a window of co-observations) and the monitor over time (ego/pose/track_monitor.py),
under one name.

Cameras on opposite sides of a street share almost no background, but they see the same people. From the
time-aligned tracks of cameras A and B (3-D positions with covariances on the common 0.4 s grid),
`TrackPoseEstimator` estimates the pose (R, t) of B relative to A, X_B = R X_A + t (metres, the convention of
`ego.pose`: what the pose registry stores for an agent relative to the ego), and `PoseMonitor` accepts it,
watches it and notices when it changes.
"""

from ego.pose.track_estimator import (
    AMBIGUOUS,
    DEGENERATE_MOTION,
    NO_DATA,
    PENDING_REASONS,
    REFUSED_REASONS,
    TOO_FEW_ASSOCIATIONS,
    TOO_FEW_POINTS,
    TrackPose,
    TrackPoseConfig,
    TrackPoseEstimator,
    TrackSnapshot,
    clean_snapshot,
    exp_so3,
    log_so3,
    weighted_kabsch,
)
from ego.pose.track_monitor import MonitorStatus, PoseMonitor, pair_chi2, pose_distance

__all__ = [
    "AMBIGUOUS", "DEGENERATE_MOTION", "NO_DATA", "PENDING_REASONS", "REFUSED_REASONS", "TOO_FEW_ASSOCIATIONS",
    "TOO_FEW_POINTS", "MonitorStatus", "PoseMonitor", "TrackPose", "TrackPoseConfig", "TrackPoseEstimator",
    "TrackSnapshot", "clean_snapshot", "exp_so3", "log_so3", "pair_chi2", "pose_distance", "weighted_kabsch",
]
