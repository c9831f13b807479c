"""The Kalman window smoother as first written, on stacked matrices: the reference `coop bench-fusion` times
the element-by-element one (ego/window_smoother.py) against, and `tests/test_window_smoother.py` compares it
with. Not used by the ego."""

from __future__ import annotations

import numpy as np

from ego.window_smoother import INITIAL_SPEED_STD, checked_inputs
from shared.timegrid import STEP_S


def smooth_states_stacked(pos: np.ndarray, cov: np.ndarray, present: np.ndarray, accel_std: float,
                  step_s: float = STEP_S, initial_speed_std: float = INITIAL_SPEED_STD,
                  last: int | None = None) -> np.ndarray:
    """`ego.window_smoother.smooth_states` as it was written first (commit cf54f22): the same filter and
    smoother on stacked (P, 2, 2) and (P, 4, 4) matrices, numpy's matmul and inv. Smoothed states of P tracks
    over T consecutive grid ticks.

    pos (P, T, 2) m and cov (P, T, 2, 2) m^2 the fused positions and their covariances (anything where
    absent), present (P, T) bool which ticks have a sample; each row's last tick should have one. Returns
    (P, T, 4) {x, y, u, v} (m, m/s): at and after a row's first sample its smoothed state given all of that
    row's samples; before its first sample NaN. With `last`, only the last `last` ticks are returned (P, last, 4)
    (the backward pass stops there; the forward one still uses every tick). ValueError for inconsistent shapes
    or an accel_std that is not > 0."""
    pos, cov, present = checked_inputs(pos, cov, present, accel_std)
    n, width = present.shape
    first = 0 if last is None else max(width - last, 0)  # the first tick returned
    dt = step_s
    q = accel_std**2
    I2 = np.eye(2)
    qpp, qpv, qvv = q * dt**4 / 4, q * dt**3 / 2, q * dt**2  # Q's blocks, times I2
    # the state's covariance in 2x2 blocks: A position, B position-velocity, D velocity; every row goes through
    # the same operations (masks, not index lists: one batched product per step)
    p = np.zeros((n, 2))
    v = np.zeros((n, 2))
    A = np.broadcast_to(I2, (n, 2, 2)).copy()  # any finite value until a row's first sample
    B = np.zeros((n, 2, 2))
    D = np.broadcast_to(I2, (n, 2, 2)).copy()
    xf = np.zeros((n, width, 4))  # filtered
    Pf = np.zeros((n, width, 4, 4))
    Pp = np.zeros((n, width, 4, 4))  # predicted into each tick from the one before
    started = np.zeros((n, width), bool)  # a row's first sample is at or before this tick
    before = np.zeros(n, bool)
    for j in range(width):
        # predict: F = [[I, dt I], [0, I]]
        p = p + dt * v
        A = A + dt * (B + B.transpose(0, 2, 1)) + dt * dt * D + qpp * I2
        B = B + dt * D + qpv * I2
        D = D + qvv * I2
        Pp[:, j, :2, :2], Pp[:, j, :2, 2:], Pp[:, j, 2:, :2], Pp[:, j, 2:, 2:] = A, B, B.transpose(0, 2, 1), D
        here = present[:, j]
        born = here & ~before
        upd = (here & before)[:, None, None]
        R = cov[:, j]
        S = A + R
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        det = np.where(upd[:, 0, 0], det, 1.0)
        S_inv = np.empty_like(S)
        S_inv[:, 0, 0], S_inv[:, 1, 1] = S[:, 1, 1] / det, S[:, 0, 0] / det
        S_inv[:, 0, 1], S_inv[:, 1, 0] = -S[:, 0, 1] / det, -S[:, 1, 0] / det
        Kp = np.where(upd, A @ S_inv, 0.0)  # gains of position and velocity, (n, 2, 2); 0: no update
        Kv = np.where(upd, B.transpose(0, 2, 1) @ S_inv, 0.0)
        r = (pos[:, j] - p)[..., None]
        p = p + (Kp @ r)[..., 0]
        v = v + (Kv @ r)[..., 0]
        # P - K S K^T with K S = [A; B^T]: A - Kp A, B - Kp B, D - Kv B
        A, B, D = A - Kp @ A, B - Kp @ B, D - Kv @ B
        A = 0.5 * (A + A.transpose(0, 2, 1))
        D = 0.5 * (D + D.transpose(0, 2, 1))
        if born.any():
            b = born[:, None]
            p = np.where(b, pos[:, j], p)
            v = np.where(b, 0.0, v)
            b3 = born[:, None, None]
            A = np.where(b3, R, A)
            B = np.where(b3, 0.0, B)
            D = np.where(b3, initial_speed_std**2 * I2, D)
        before = before | here
        started[:, j] = before
        xf[:, j, :2], xf[:, j, 2:] = p, v
        Pf[:, j, :2, :2], Pf[:, j, :2, 2:], Pf[:, j, 2:, :2], Pf[:, j, 2:, 2:] = A, B, B.transpose(0, 2, 1), D
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    eye = np.eye(4)
    out = np.where(started[..., None], xf, np.nan)
    xs, Ps = xf[:, -1], Pf[:, -1]  # the last tick: the filter's estimate
    for j in range(width - 2, first - 1, -1):
        ok = started[:, j]  # then tick j + 1 is started too
        if not ok.any():
            break  # no row has begun this early
        Pn = np.where(ok[:, None, None], Pp[:, j + 1], eye)
        C = Pf[:, j] @ F.T @ np.linalg.inv(Pn)
        pred = xf[:, j] @ F.T
        xs = np.where(ok[:, None], xf[:, j] + (C @ (xs - pred)[..., None])[..., 0], xs)
        Ps = np.where(ok[:, None, None], Pf[:, j] + C @ (Ps - Pn) @ C.transpose(0, 2, 1), Ps)
        out[:, j] = np.where(ok[:, None], xs, np.nan)
    return out[:, first:]
