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

Pedestrians walk straight most of the time and turn or stop now and then. A low `accel_std` smooths the
straight stretches (the forecast then barely moves from one tick to the next) but lags a turn by seconds. With
`maneuver_accel_std`, a step the prediction cannot explain (the measurement beyond the chi^2_2(0.99) gate of
the predicted position) on the second step in a row gets that larger noise instead, so the estimate follows
the turn within two or three steps; one step beyond the gate alone is as often an outlier of the detector (the
simulated agents' positions have heavier tails than a Gaussian), and giving it the large noise swung the
forecasts: noise-level switching on the innovation test (Bar-Shalom, Li & Kirubarajan, "Estimation with
Applications to Tracking and Navigation", 2001, sec. 11.2), cheaper than an interacting multiple model and
as exact to replay.
"""

from __future__ import annotations

import numpy as np

from shared.timegrid import PRED_STEPS, STEP_S

INITIAL_SPEED_STD = 1.5  # m/s, 1-sigma per axis of a track's velocity before its second position
MANEUVER_GATE = 9.21  # chi^2 with 2 degrees of freedom at 0.99
MANEUVER_STEPS = 2  # consecutive steps beyond the gate that make a manoeuvre (one is an outlier as often)


def checked_inputs(pos: np.ndarray, cov: np.ndarray, present: np.ndarray,
                   accel_std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`smooth_states`' inputs as float64, float64 and bool arrays; ValueError for inconsistent shapes or an
    accel_std that is not > 0."""
    pos = np.asarray(pos, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    present = np.asarray(present, dtype=bool)
    if pos.ndim != 3 or pos.shape[2] != 2 or cov.shape != pos.shape + (2,) or present.shape != pos.shape[:2]:
        raise ValueError(f"smooth_states: pos (P, T, 2), cov (P, T, 2, 2), present (P, T) expected, got "
                         f"{pos.shape}, {cov.shape}, {present.shape}")
    if not accel_std > 0:
        raise ValueError(f"smooth_states: accel_std must be > 0 m/s^2, got {accel_std}")
    return pos, cov, present


def smooth_states(pos: np.ndarray, cov: np.ndarray, present: np.ndarray, accel_std: float,
                  step_s: float = STEP_S, initial_speed_std: float = INITIAL_SPEED_STD,
                  last: int | None = None, maneuver_accel_std: float | None = None,
                  maneuver_gate: float = MANEUVER_GATE, maneuver_steps: int = MANEUVER_STEPS) -> np.ndarray:
    """Smoothed states of P tracks over T consecutive grid ticks.

    pos (P, T, 2) m and cov (P, T, 2, 2) m^2 the fused positions and their covariances (anything finite where
    absent), present (P, T) bool which ticks have a sample; each row's last tick should have one. Returns
    (P, T, 4) {x, y, u, v} (m, m/s): at and after a row's first sample its smoothed state given all of that
    row's samples; before its first sample NaN. With `last`, only the last `last` ticks are returned (P, last, 4)
    (the backward pass stops there; the forward one still uses every tick). With `maneuver_accel_std`, a step
    whose measurement lies beyond `maneuver_gate` (squared Mahalanobis distance of the innovation) from its
    prediction, and so were the `maneuver_steps` - 1 updated steps before it, is a manoeuvre: its process noise
    is that white acceleration's instead of `accel_std`'s (the filter re-predicts that step with it, and the
    backward pass uses the same noise). ValueError for inconsistent shapes, a noise that is not > 0 or
    maneuver_steps < 1.

    Every row goes through the same operations (masks, not index lists), on the 2 x 2 blocks of the state's
    covariance written out element by element: numpy's stacked products and inverses of thousands of 2 x 2
    and 4 x 4 matrices cost far more than the few multiplications each needs."""
    return smooth_states_and_cov(pos, cov, present, accel_std, step_s, initial_speed_std, last, maneuver_accel_std,
                                 maneuver_gate, maneuver_steps)[0]


def smooth_states_and_cov(pos: np.ndarray, cov: np.ndarray, present: np.ndarray, accel_std: float,
                          step_s: float = STEP_S, initial_speed_std: float = INITIAL_SPEED_STD,
                          last: int | None = None, maneuver_accel_std: float | None = None,
                          maneuver_gate: float = MANEUVER_GATE,
                          maneuver_steps: int = MANEUVER_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """`smooth_states` and the covariance (P, 4, 4) of each row's state at the last tick (the filter's there, so the
    smoother's too), in the order {x, y, u, v}: the uncertainty of the state a forecast starts from."""
    pos, cov, present = checked_inputs(pos, cov, present, accel_std)
    if maneuver_accel_std is not None and not maneuver_accel_std > 0:
        raise ValueError(f"smooth_states: maneuver_accel_std must be > 0 m/s^2 or None, got {maneuver_accel_std}")
    if maneuver_steps < 1:
        raise ValueError(f"smooth_states: maneuver_steps must be >= 1, got {maneuver_steps}")
    n, width = present.shape
    first = 0 if last is None else max(width - last, 0)  # the first tick returned
    dt = step_s
    q = accel_std**2
    qpp, qpv, qvv = q * dt**4 / 4, q * dt**3 / 2, q * dt**2  # Q's blocks, times I2
    s0 = initial_speed_std**2
    # tick-major copies, so that each tick's values are contiguous
    zx, zy = np.ascontiguousarray(pos[..., 0].T), np.ascontiguousarray(pos[..., 1].T)
    rxx, ryy = np.ascontiguousarray(cov[..., 0, 0].T), np.ascontiguousarray(cov[..., 1, 1].T)
    rxy = np.ascontiguousarray(0.5 * (cov[..., 0, 1] + cov[..., 1, 0]).T)
    pres_t = np.ascontiguousarray(present.T)
    # the state and its covariance in 2 x 2 blocks: A position (symmetric: axx, axy, ayy), B position-velocity
    # (bxu bxv / byu byv), D velocity (symmetric: duu, duv, dvv); any finite values until a row's first sample
    px, py, vx, vy = (np.zeros(n) for _ in range(4))
    axx, axy, ayy = np.ones(n), np.zeros(n), np.ones(n)
    bxu, bxv, byu, byv = (np.zeros(n) for _ in range(4))
    duu, duv, dvv = np.ones(n), np.zeros(n), np.ones(n)
    xf = np.zeros((4, width, n))  # filtered states, component-major
    Pf = np.zeros((10, width, n))  # filtered covariance: axx axy ayy bxu bxv byu byv duu duv dvv
    Pp = np.zeros((10, width, n))  # predicted into each tick from the one before
    started = np.zeros((width, n), bool)  # a row's first sample is at or before this tick
    before = np.zeros(n, bool)
    beyond = np.zeros(n, int)  # consecutive updated steps whose innovation crossed the gate, up to this one
    for j in range(width):
        # predict: F = [[I, dt I], [0, I]]
        px, py = px + dt * vx, py + dt * vy
        axx, axy, ayy = (axx + dt * (bxu + bxu) + dt * dt * duu + qpp, axy + dt * (bxv + byu) + dt * dt * duv,
                         ayy + dt * (byv + byv) + dt * dt * dvv + qpp)
        bxu, bxv, byu, byv = bxu + dt * duu + qpv, bxv + dt * duv, byu + dt * duv, byv + dt * dvv + qpv
        duu, dvv = duu + qvv, dvv + qvv
        here = pres_t[j]
        born = here & ~before
        upd = here & before
        # S = A + R, its inverse [[si, sj], [sj, sk]] below
        sa, sb, sc = axx + rxx[j], axy + rxy[j], ayy + ryy[j]
        det = np.where(upd, sa * sc - sb * sb, 1.0)
        if maneuver_accel_std is not None:
            # positions that the prediction does not explain (squared Mahalanobis distance beyond the gate) on
            # `maneuver_steps` updates in a row are a turn or a stop: this step's process noise is raised to
            # the manoeuvre's (and S with it)
            rx, ry = zx[j] - px, zy[j] - py
            crossed = upd & ((sc * rx * rx - 2.0 * sb * rx * ry + sa * ry * ry) > maneuver_gate * det)
            beyond = np.where(crossed, beyond + 1, np.where(here, 0, beyond))
            turned = crossed & (beyond >= maneuver_steps)
            if turned.any():
                extra = maneuver_accel_std**2 - q
                axx = axx + np.where(turned, extra * dt**4 / 4, 0.0)
                ayy = ayy + np.where(turned, extra * dt**4 / 4, 0.0)
                bxu = bxu + np.where(turned, extra * dt**3 / 2, 0.0)
                byv = byv + np.where(turned, extra * dt**3 / 2, 0.0)
                duu = duu + np.where(turned, extra * dt**2, 0.0)
                dvv = dvv + np.where(turned, extra * dt**2, 0.0)
                sa, sc = axx + rxx[j], ayy + ryy[j]
                det = np.where(upd, sa * sc - sb * sb, 1.0)
        Pp[:, j] = axx, axy, ayy, bxu, bxv, byu, byv, duu, duv, dvv
        si, sj, sk = sc / det, -sb / det, sa / det
        # gains Kp = A S^-1, Kv = B^T S^-1 (0 where no update)
        kp00, kp01 = np.where(upd, axx * si + axy * sj, 0.0), np.where(upd, axx * sj + axy * sk, 0.0)
        kp10, kp11 = np.where(upd, axy * si + ayy * sj, 0.0), np.where(upd, axy * sj + ayy * sk, 0.0)
        kv00, kv01 = np.where(upd, bxu * si + byu * sj, 0.0), np.where(upd, bxu * sj + byu * sk, 0.0)
        kv10, kv11 = np.where(upd, bxv * si + byv * sj, 0.0), np.where(upd, bxv * sj + byv * sk, 0.0)
        rx, ry = np.where(upd, zx[j] - px, 0.0), np.where(upd, zy[j] - py, 0.0)
        px, py = px + kp00 * rx + kp01 * ry, py + kp10 * rx + kp11 * ry
        vx, vy = vx + kv00 * rx + kv01 * ry, vy + kv10 * rx + kv11 * ry
        # P - K S K^T with K S = [A; B^T]: A - Kp A, B - Kp B, D - Kv B (A and D symmetrised)
        axx, axy, ayy, bxu, bxv, byu, byv, duu, duv, dvv = (
            axx - (kp00 * axx + kp01 * axy),
            axy - 0.5 * ((kp00 * axy + kp01 * ayy) + (kp10 * axx + kp11 * axy)),
            ayy - (kp10 * axy + kp11 * ayy),
            bxu - (kp00 * bxu + kp01 * byu), bxv - (kp00 * bxv + kp01 * byv),
            byu - (kp10 * bxu + kp11 * byu), byv - (kp10 * bxv + kp11 * byv),
            duu - (kv00 * bxu + kv01 * byu),
            duv - 0.5 * ((kv00 * bxv + kv01 * byv) + (kv10 * bxu + kv11 * byu)),
            dvv - (kv10 * bxv + kv11 * byv))
        if born.any():
            px, py = np.where(born, zx[j], px), np.where(born, zy[j], py)
            vx, vy = np.where(born, 0.0, vx), np.where(born, 0.0, vy)
            axx, axy, ayy = np.where(born, rxx[j], axx), np.where(born, rxy[j], axy), np.where(born, ryy[j], ayy)
            bxu, bxv, byu, byv = (np.where(born, 0.0, x) for x in (bxu, bxv, byu, byv))
            duu, duv, dvv = np.where(born, s0, duu), np.where(born, 0.0, duv), np.where(born, s0, dvv)
        before = before | here
        started[j] = before
        xf[:, j] = px, py, vx, vy
        Pf[:, j] = axx, axy, ayy, bxu, bxv, byu, byv, duu, duv, dvv
    out = np.where(started[..., None], xf.transpose(1, 2, 0), np.nan)  # (width, n, 4)
    xs = xf[:, -1].copy()  # the last tick: the filter's estimate
    for j in range(width - 2, first - 1, -1):
        ok = started[j]  # then tick j + 1 is started too
        if not ok.any():
            break  # no row has begun this early
        # x_s[j] = x_f[j] + Pf[j] F^T Pp[j+1]^-1 (x_s[j+1] - F x_f[j]); only the smoothed states are needed
        fx, fy, fu, fv = xf[:, j]
        d1x, d1y = xs[0] - (fx + dt * fu), xs[1] - (fy + dt * fv)
        d2x, d2y = xs[2] - fu, xs[3] - fv
        axx, axy, ayy, bxu, bxv, byu, byv, duu, duv, dvv = Pp[:, j + 1]
        # y = Pp^-1 d by blocks: with A^-1 d1 and A^-1 B, the Schur complement T = D - B^T A^-1 B
        da = axx * ayy - axy * axy
        ia, ib, ic = ayy / da, -axy / da, axx / da
        u1x, u1y = ia * d1x + ib * d1y, ib * d1x + ic * d1y  # A^-1 d1
        w00, w01 = ia * bxu + ib * byu, ia * bxv + ib * byv  # A^-1 B
        w10, w11 = ib * bxu + ic * byu, ib * bxv + ic * byv
        t00 = duu - (bxu * w00 + byu * w10)
        t01 = duv - (bxu * w01 + byu * w11)
        t11 = dvv - (bxv * w01 + byv * w11)
        r2x, r2y = d2x - (bxu * u1x + byu * u1y), d2y - (bxv * u1x + byv * u1y)  # d2 - B^T A^-1 d1
        det_t = t00 * t11 - t01 * t01
        y2x, y2y = (t11 * r2x - t01 * r2y) / det_t, (t00 * r2y - t01 * r2x) / det_t
        y1x, y1y = u1x - (w00 * y2x + w01 * y2y), u1y - (w10 * y2x + w11 * y2y)
        # Pf[j] F^T y, F^T y = [y1, dt y1 + y2]
        axx, axy, ayy, bxu, bxv, byu, byv, duu, duv, dvv = Pf[:, j]
        zx2, zy2 = dt * y1x + y2x, dt * y1y + y2y
        cx = axx * y1x + axy * y1y + bxu * zx2 + bxv * zy2
        cy = axy * y1x + ayy * y1y + byu * zx2 + byv * zy2
        cu = bxu * y1x + byu * y1y + duu * zx2 + duv * zy2
        cv = bxv * y1x + byv * y1y + duv * zx2 + dvv * zy2
        new = np.stack([fx + cx, fy + cy, fu + cu, fv + cv])
        xs = np.where(ok, new, xs)
        out[j] = np.where(ok[:, None], xs.T, np.nan)
    axx, axy, ayy, bxu, bxv, byu, byv, duu, duv, dvv = Pf[:, -1]
    last_cov = np.stack([np.stack([axx, axy, bxu, bxv], -1), np.stack([axy, ayy, byu, byv], -1),
                         np.stack([bxu, byu, duu, duv], -1), np.stack([bxv, byv, duv, dvv], -1)], 1)
    return out.transpose(1, 0, 2)[:, first:], last_cov


def propagated_state_cov(state_cov: np.ndarray, anchor_cov: np.ndarray, steps: int = PRED_STEPS,
                         step_s: float = STEP_S) -> np.ndarray:
    """(K, steps, 2, 2) covariance, at each forecast step k, of the position a constant-velocity extrapolation
    of a window's last state reaches k * step_s later: A_k P A_k^T with A_k = [I, k step_s I] and P the state's
    covariance `state_cov` (K, 4, 4) {x, y, u, v}; plus the part of the position's own covariance `anchor_cov`
    (K, 2, 2) (the fused position's: the pose's error is systematic, so the smoother does not reduce it) that
    exceeds the state's position block, (anchor - P_xx) with negative eigenvalues clipped to 0. So it is
    the anchor's covariance plus what the velocity's uncertainty adds, k step_s (P_xv + P_vx) + (k step_s)^2
    P_vv, whenever the anchor's covariance is at least the state's (the usual case), and never indefinite."""
    pxx, pxv, pvv = state_cov[:, 0:2, 0:2], state_cov[:, 0:2, 2:4], state_cov[:, 2:4, 2:4]
    w, v = np.linalg.eigh(anchor_cov - pxx)
    excess = np.einsum("kij,kj,klj->kil", v, np.maximum(w, 0.0), v)
    h = (np.arange(1, steps + 1) * step_s)[None, :, None, None]
    cross = pxv + np.swapaxes(pxv, 1, 2)
    return (pxx + excess)[:, None] + h * cross[:, None] + h * h * pvv[:, None]
