"""What the ground truth itself can explain: a camera trajectory with timestamps (motion capture, TUM
format), the relative pose of two frames under a shift of the ground truth's clock, and the uncertainty of
that relative pose when each frame's timestamp is uncertain.

A motion-capture trajectory is sampled on its own clock (TUM fr1: 100 Hz) and the camera stamps its frames
on another; an offset or jitter between them, and the rolling shutter (a frame is exposed row by row over
most of its 33 ms interval), make the ground truth of a pair the pose at a slightly wrong time. The error
this causes is the trajectory's angular and linear speed times the time error: `timing_sigma` gives it to
first order for independent errors of each frame's stamp. These are diagnostics beside the calibration of
the estimator's own sigma, not part of it.

Conventions: poses T_w_c (4, 4) camera to world (X_w = R X_c + t), metres; the relative pose of frames
(a, b) is T_ba = inv(T_w_b) T_w_a (X_b = T_ba X_a), as in pairs.txt and `ego.pose.datasets.PairSpec`.
Times in seconds, quaternions Hamilton with the scalar last (x, y, z, w).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from shared.errors import ConfigError

# Step (s) of the numerical derivatives of the relative pose with respect to a frame's time: two samples of
# a 100 Hz motion capture, so that one sample's noise does not dominate the speed.
SPEED_STEP_S = 0.02


@dataclass(frozen=True)
class Trajectory:
    """Camera poses over time: stamps (N,) s, increasing; positions (N, 3) m; quaternions (N, 4) x y z w,
    camera to world."""

    stamps: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray


def read_trajectory(path: Path) -> Trajectory:
    """A TUM-format trajectory (`timestamp tx ty tz qx qy qz qw` lines, `#` comments, an optional header
    line of those names); ConfigError naming the
    file and line when a line is not 8 numbers or the stamps do not increase."""
    if not path.is_file():
        raise ConfigError(f"{path}: trajectory file not found")
    rows: list[list[float]] = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        words = line.split("#", 1)[0].split()
        if not words or (not rows and words[0] == "timestamp"):  # a column header (this copy of TUM's has one)
            continue
        try:
            vals = [float(w) for w in words]
        except ValueError:
            raise ConfigError(f"{path}:{lineno}: expected 8 numbers (timestamp tx ty tz qx qy qz qw)") from None
        if len(vals) != 8 or not all(math.isfinite(v) for v in vals):
            raise ConfigError(f"{path}:{lineno}: expected 8 finite numbers (timestamp tx ty tz qx qy qz qw)")
        rows.append(vals)
    if len(rows) < 2:
        raise ConfigError(f"{path}: a trajectory needs at least 2 poses, got {len(rows)}")
    a = np.array(rows)
    if not np.all(np.diff(a[:, 0]) > 0):
        raise ConfigError(f"{path}: timestamps must increase")
    q = a[:, 4:8]
    norms = np.linalg.norm(q, axis=1)
    if not np.all(norms > 0.5):
        raise ConfigError(f"{path}: a quaternion is far from unit length")
    return Trajectory(a[:, 0], a[:, 1:4], q / norms[:, None])


def pose_at(traj: Trajectory, t: float) -> np.ndarray:
    """T_w_c (4, 4) at time t (s): linear in position, slerp in rotation between the two samples around t;
    ConfigError outside the trajectory's time span."""
    s = traj.stamps
    if not s[0] <= t <= s[-1]:
        raise ConfigError(f"time {t:.6f} s is outside the trajectory ({s[0]:.3f}..{s[-1]:.3f} s)")
    i = min(max(int(np.searchsorted(s, t)) - 1, 0), len(s) - 2)
    u = (t - s[i]) / (s[i + 1] - s[i])
    q0, q1 = traj.quaternions[i], traj.quaternions[i + 1]
    if float(q0 @ q1) < 0:
        q1 = -q1
    r0 = Rotation.from_quat(q0)
    rel = (r0.inv() * Rotation.from_quat(q1)).as_rotvec()
    T = np.eye(4)
    T[:3, :3] = (r0 * Rotation.from_rotvec(u * rel)).as_matrix()
    T[:3, 3] = (1 - u) * traj.positions[i] + u * traj.positions[i + 1]
    return T


def relative_pose(traj: Trajectory, t_a: float, t_b: float, shift: float = 0.0) -> np.ndarray:
    """T_ba (4, 4) of the frames stamped t_a and t_b (s), with the trajectory read at t + shift (s)."""
    Ta, Tb = pose_at(traj, t_a + shift), pose_at(traj, t_b + shift)
    Tb_inv = np.eye(4)
    Tb_inv[:3, :3] = Tb[:3, :3].T
    Tb_inv[:3, 3] = -Tb[:3, :3].T @ Tb[:3, 3]
    return Tb_inv @ Ta


def speeds(traj: Trajectory, t: float) -> tuple[float, float]:
    """Angular speed (deg/s) and linear speed (m/s) of the camera at time t, central differences over
    +-SPEED_STEP_S / 2."""
    h = SPEED_STEP_S / 2
    T0, T1 = pose_at(traj, t - h), pose_at(traj, t + h)
    w = Rotation.from_matrix(T0[:3, :3].T @ T1[:3, :3]).as_rotvec()
    return math.degrees(float(np.linalg.norm(w))) / (2 * h), float(np.linalg.norm(T1[:3, 3] - T0[:3, 3])) / (2 * h)


@dataclass(frozen=True)
class TimingSigma:
    """Uncertainty of a ground-truth relative pose from the timestamps: rotation (deg) and translation (m),
    first order, for independent errors of sigma_s (s) in each frame's stamp; and the speeds behind it."""

    rot_deg: float
    trans_m: float
    angular_speed_deg_s: tuple[float, float]
    linear_speed_m_s: tuple[float, float]


def timing_sigma(traj: Trajectory, t_a: float, t_b: float, sigma_s: float) -> TimingSigma:
    """How far the ground truth T_ba of frames stamped t_a, t_b (s) moves, 1 sigma, when each stamp is off by
    an independent error of sigma_s (s): sqrt of the sum over the two frames of |d pose / d t|^2 sigma_s^2
    (rotation as the angle of the rotation vector, translation as a 3-vector)."""
    h = SPEED_STEP_S / 2
    rot2 = trans2 = 0.0
    for da, db in ((h, 0.0), (0.0, h)):
        Tp = relative_pose(traj, t_a + da, t_b + db)
        Tm = relative_pose(traj, t_a - da, t_b - db)
        dw = Rotation.from_matrix(Tm[:3, :3].T @ Tp[:3, :3]).as_rotvec() / (2 * h)
        dt = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        rot2 += float(dw @ dw)
        trans2 += float(dt @ dt)
    wa, va = speeds(traj, t_a)
    wb, vb = speeds(traj, t_b)
    return TimingSigma(math.degrees(math.sqrt(rot2)) * sigma_s, math.sqrt(trans2) * sigma_s, (wa, wb), (va, vb))
