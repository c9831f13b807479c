"""Errors of an estimated relative pose against ground truth, degrees."""

from __future__ import annotations

import math

import numpy as np

from shared.geometry import rotation_angle_deg


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_est^T R_gt, degrees: arccos((tr(R_est^T R_gt) - 1) / 2)."""
    return rotation_angle_deg(R_est, R_gt)


def translation_direction_error_deg(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle between the directions of t_est and t_gt, degrees (NaN if either is zero)."""
    ne, ng = float(np.linalg.norm(t_est)), float(np.linalg.norm(t_gt))
    if ne == 0 or ng == 0:
        return math.nan
    c = float(t_est @ t_gt) / (ne * ng)
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
