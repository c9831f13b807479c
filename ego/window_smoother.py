"""The observed window a forecast starts from, estimated by a constant-velocity Kalman smoother.

A fused track's positions on the 0.4 s grid carry the tracker's noise (and, across a camera switch, the
cameras' disagreement). Backward differences of them are velocities with about sqrt(2) / 0.4 s = 3.5 times
the position noise per axis, and a forecast extrapolates that velocity 4.8 s ahead: the forecasts jump from
tick to tick by far more than the pedestrian moves. This module estimates each tick's state {x, y, u, v}
from every fused position the track has up to its last tick, weighted by the position covariances the agents
publish: a Kalman filter forward, a Rauch-Tung-Striebel pass back. Only past and present positions enter (the
smoothed state of tick k uses ticks up to the window's last one, never beyond it), so it looks into no
future the forecast is scored on; the last tick's state is the filter's own estimate.

Model (per axis, white acceleration held over each step, as in agent/tracker.py): x_{k+1} = F x_k + w,
F = [[1, dt], [0, 1]], Q = a^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]] with `accel_std` a (m/s^2); position
measurement z_k = x_k + e, e ~ N(0, R_k). A track starts at its first sample with that position and
velocity 0 +- `initial_speed_std`.
"""

from __future__ import annotations

import numpy as np

from shared.timegrid import STEP_S

INITIAL_SPEED_STD = 1.5  # m/s, 1-sigma per axis of a track's velocity before its second position


def _transition(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """F (4, 4) and Q (4, 4) of the state [x, y, u, v] over dt s."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    q = accel_std**2
    Q = np.zeros((4, 4))
    Q[:2, :2] = q * dt**4 / 4 * np.eye(2)
    Q[:2, 2:] = Q[2:, :2] = q * dt**3 / 2 * np.eye(2)
    Q[2:, 2:] = q * dt**2 * np.eye(2)
    return F, Q


def smooth_states(pos: np.ndarray, cov: np.ndarray, present: np.ndarray, accel_std: float,
                  step_s: float = STEP_S, initial_speed_std: float = INITIAL_SPEED_STD) -> np.ndarray:
    """Smoothed states of P tracks over T consecutive grid ticks.

    pos (P, T, 2) m and cov (P, T, 2, 2) m^2 the fused positions and their covariances (anything where
    absent), present (P, T) bool which ticks have a sample; each row's last tick should have one. Returns
    (P, T, 4) {x, y, u, v} (m, m/s): at and after a row's first sample its smoothed state given all of that
    row's samples; before its first sample NaN. ValueError for inconsistent shapes or an accel_std that is not > 0."""
    pos = np.asarray(pos, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    present = np.asarray(present, dtype=bool)
    if pos.ndim != 3 or pos.shape[2] != 2 or cov.shape != pos.shape + (2,) or present.shape != pos.shape[:2]:
        raise ValueError(f"smooth_states: pos (P, T, 2), cov (P, T, 2, 2), present (P, T) expected, got "
                         f"{pos.shape}, {cov.shape}, {present.shape}")
    if not accel_std > 0:
        raise ValueError(f"smooth_states: accel_std must be > 0 m/s^2, got {accel_std}")
    n, width = present.shape
    F, Q = _transition(step_s, accel_std)
    x = np.zeros((n, 4))
    P = np.zeros((n, 4, 4))
    xf = np.full((n, width, 4), np.nan)  # filtered
    Pf = np.zeros((n, width, 4, 4))
    xp = np.zeros((n, width, 4))  # predicted into each tick from the one before
    Pp = np.zeros((n, width, 4, 4))
    started = np.zeros(n, bool)
    eye = np.eye(4)
    for j in range(width):
        # predict the started rows into tick j
        x = np.where(started[:, None], x @ F.T, x)
        P = np.where(started[:, None, None], F @ P @ F.T + Q, P)
        xp[:, j], Pp[:, j] = x, P
        born = present[:, j] & ~started
        if born.any():
            x[born] = np.concatenate([pos[born, j], np.zeros((int(born.sum()), 2))], axis=1)
            P[born] = 0.0
            P[born, :2, :2] = cov[born, j]
            P[born, 2:, 2:] = initial_speed_std**2 * np.eye(2)
        upd = present[:, j] & started
        if upd.any():
            Pu = P[upd]
            S = Pu[:, :2, :2] + cov[upd, j]
            K = np.linalg.solve(S, Pu[:, :2, :]).transpose(0, 2, 1)  # (m, 4, 2) = P H^T S^-1 (S symmetric)
            x[upd] = x[upd] + np.einsum("mij,mj->mi", K, pos[upd, j] - x[upd, :2])
            IKH = eye - np.concatenate([K, np.zeros_like(K)], axis=2)
            Pn = IKH @ Pu @ IKH.transpose(0, 2, 1) + K @ cov[upd, j] @ K.transpose(0, 2, 1)  # Joseph form
            P[upd] = 0.5 * (Pn + Pn.transpose(0, 2, 1))
        started |= present[:, j]
        xf[:, j] = np.where(started[:, None], x, np.nan)
        Pf[:, j] = P
    out = xf.copy()
    xs, Ps = x.copy(), P.copy()  # the last tick: the filter's estimate
    for j in range(width - 2, -1, -1):
        ok = started & np.isfinite(xf[:, j, 0])
        if not ok.any():
            continue
        # C = Pf_j F^T Pp_{j+1}^-1
        C = np.linalg.solve(Pp[ok, j + 1], F @ Pf[ok, j]).transpose(0, 2, 1)
        xs_ok = xf[ok, j] + np.einsum("mij,mj->mi", C, xs[ok] - xp[ok, j + 1])
        Ps_ok = Pf[ok, j] + C @ (Ps[ok] - Pp[ok, j + 1]) @ C.transpose(0, 2, 1)
        xs[ok], Ps[ok] = xs_ok, Ps_ok
        out[ok, j] = xs_ok
    return out
