"""Relative pose of two cameras from the pedestrians both see: the estimator (pure functions of arrays and one
window of co-observations; the monitor over time is ego/pose/track_monitor.py).

Cameras on opposite sides of a street share almost no background, but they see the same people. Every agent
publishes 3-D tracks with covariances on the common 0.4 s grid; from the time-aligned tracks of cameras A and B
this module estimates the pose (R, t) of B relative to A, X_B = R X_A + t (metres, the convention of
`ego.pose`: what the pose registry stores for an agent relative to the ego).

How (`TrackPoseEstimator.estimate`):

* candidates: a track i of A and a track j of B co-visible on at least `min_common_ticks` ticks of the
  association window; a rigid motion keeps distances, so a candidate whose trajectory shape (the distance
  walked over a lag) differs beyond its noise is dropped;
* compatibility: two candidates (i1, j1), (i2, j2) can be the same two pedestrians only if the distance
  between i1 and i2 in A equals the one between j1 and j2 in B at every common tick (chi-square gate with the
  track covariances along the line between them);
* RANSAC over compatible pairs of candidates: their co-observed positions give a minimal weighted Kabsch fit,
  scored by how many other candidates it explains (one-to-one, chi-square gate);
* refinement: Gauss-Newton on the Mahalanobis cost of every co-observed position of the associated tracks over
  `fit_ticks` (so the pose sharpens as evidence accumulates), with S = R Sigma_A R^T + Sigma_B per point,
  re-associating every candidate by its chi-square under the refined pose; positions of an associated pair
  that do not fit (an id given to someone else earlier in the fit window) are left out;
  `estimate(prior=(R, t))` starts here from an accepted pose, without the search (the monitor's refinement);
* covariance: the inverse information matrix (infinite in a direction it does not constrain), inflated by the
  fit's chi-square per degree of freedom when above
  one and by (1 + rho) / (1 - rho) for the lag-1 correlation rho of the whitened residuals along a track
  (tracker outputs are smoothed: consecutive ticks are not independent evidence).

Refusals carry a stable `reason` key. "pending" (not enough evidence yet): NO_DATA, TOO_FEW_ASSOCIATIONS,
TOO_FEW_POINTS. "refused" (the evidence speaks against a pose): AMBIGUOUS (a conflicting association explains
nearly as much), DEGENERATE_MOTION (the co-observed motion leaves a direction undetermined: the sigma bounds).
Acceptance rests on the computed uncertainty (`max_rotation_sigma_deg`, `max_translation_sigma_m`) and on the
chance level: two associations always fit each other, so at least one more must confirm the pose
(`min_associations` >= 3), and no conflicting explanation may come close (`ambiguity_ratio`).

Planar mode (agents publishing in the "ground" frame: a homography's plane, positions X, Y, 0): only X, Y are
used; the pose is a rotation about the plane's normal (Z) and a translation in the plane; the covariance's
other rows are zero.

Covariance perturbation convention: R <- exp([w]x) R, t <- t + d, covariance of
(w rad, d m), a (6, 6) array.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ego.pose.chi2 import chi2_quantile_cached, chi2_quantile_int
from ego.pose.track_config import TrackPoseConfig

NO_DATA = "no_data"
TOO_FEW_ASSOCIATIONS = "too_few_associations"
TOO_FEW_POINTS = "too_few_points"
AMBIGUOUS = "ambiguous"
DEGENERATE_MOTION = "degenerate_motion"
PENDING_REASONS = (NO_DATA, TOO_FEW_ASSOCIATIONS, TOO_FEW_POINTS)
REFUSED_REASONS = (AMBIGUOUS, DEGENERATE_MOTION)

MIN_VAR = 1e-8  # m^2: floor on a variance (a track covariance of exactly zero would make a gate infinitely tight)


@dataclass(frozen=True, eq=False)
class TrackSnapshot:
    """One agent's tracks at one 0.4 s grid tick, in its own frame (the TrackBatch's frame).

    ids: (n,) int64 track ids, unique; positions: (n, 3) m; covariances: (n, 3, 3) m^2 (callers substitute a
    default isotropic one where the wire has None). `sanitized` makes any arrays into a valid snapshot and marks
    it `clean`: the estimator takes such a snapshot as it is (one shared by several camera pairs is sanitized
    once)."""

    ids: np.ndarray
    positions: np.ndarray
    covariances: np.ndarray
    clean: bool = False

    @staticmethod
    def empty() -> TrackSnapshot:
        return TrackSnapshot(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)), True)

    @staticmethod
    def sanitized(ids: object, positions: object, covariances: object) -> TrackSnapshot:
        """A valid snapshot from arbitrary input, never raising: rows whose id, position or covariance is
        missing, non-finite or of the wrong shape are dropped, as are repeated ids (the first is kept);
        covariances are symmetrised and their eigenvalues floored at 1e-8 m^2."""
        try:
            i = np.asarray(ids).reshape(-1)
            p = np.asarray(positions, dtype=float)
            c = np.asarray(covariances, dtype=float)
            n = len(i)
            if n == 0 or p.shape != (n, 3) or c.shape != (n, 3, 3) or not np.issubdtype(i.dtype, np.number):
                return TrackSnapshot.empty()
            fi = np.asarray(i, dtype=float)
            rows = np.flatnonzero(np.isfinite(fi) & (np.abs(fi) < 2.0**62) & (fi == np.round(fi)))
            _, i, p, c = sanitized_rows(np.zeros(len(rows), np.int64), fi[rows].astype(np.int64), p[rows], c[rows])
            return TrackSnapshot(i, p, c, True)
        except (TypeError, ValueError, OverflowError, np.linalg.LinAlgError):
            return TrackSnapshot.empty()


def above_floor(c: np.ndarray) -> np.ndarray:
    """Which symmetric c (n, 3, 3) have all eigenvalues above MIN_VAR (then flooring changes nothing), (n,)
    bool: c - MIN_VAR I positive definite by its leading principal minors (Sylvester), in closed form."""
    m = c - MIN_VAR * np.eye(3)
    a, b, cc, e, f, i = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2], m[:, 1, 1], m[:, 1, 2], m[:, 2, 2]
    m2 = a * e - b * b
    det = a * (e * i - f * f) - b * (b * i - f * cc) + cc * (b * f - e * cc)
    return (a > 0) & (m2 > 0) & (det > 0)


def sanitized_rows(group: np.ndarray, ids: np.ndarray, positions: np.ndarray, covariances: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows of several snapshots at once, as `TrackSnapshot.sanitized` keeps those of one: `group` (n,)
    int64, each row's snapshot (non-decreasing), `ids` (n,) int64, `positions` (n, 3), `covariances`
    (n, 3, 3). Rows with a non-finite number are dropped, and repeated ids of a snapshot (its first is kept);
    covariances are symmetrised, and in a snapshot where one has an eigenvalue at or below MIN_VAR all are
    floored there. Returns the rows kept, in their order: (group, ids, positions, covariances)."""
    ok = np.flatnonzero(np.isfinite(positions).all(axis=1) & np.isfinite(covariances).all(axis=(1, 2)))
    order = ok[np.lexsort((ids[ok], group[ok]))]  # stable: a repeated id's rows keep their order
    first = np.ones(len(order), bool)
    first[1:] = (group[order][1:] != group[order][:-1]) | (ids[order][1:] != ids[order][:-1])
    keep = np.sort(order[first])
    g, i, p, c = group[keep], ids[keep], positions[keep], covariances[keep]
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    low = np.isin(g, g[~above_floor(c)])
    if low.any():
        lam, vec = np.linalg.eigh(c[low])
        c[low] = (vec * np.maximum(lam, MIN_VAR)[:, None, :]) @ np.swapaxes(vec, 1, 2)
    return g, i, p, c


@dataclass(frozen=True, eq=False)
class TrackPose:
    """A relative pose from tracks, or why there is none.

    status: "ok" | "pending" (not enough evidence yet) | "refused"; reason: "" when ok, else a stable key
    (module docstring); detail: one human sentence. R (3, 3), t (3,) m with X_B = R X_A + t, None unless ok.
    covariance: (6, 6) of (rotation vector rad, t m), perturbation R <- exp(w) R, t <- t + d (None unless ok;
    planar: only rows/columns w_z, t_x, t_y nonzero). rotation_sigma_deg, translation_sigma_m: 1-sigma of the
    worst-determined direction (sqrt of the largest eigenvalue of the block). associations: (id_a, id_b) pairs
    judged to be the same pedestrian; points: co-observed positions in the fit; residual_m: RMS fit residual.
    pairs: the associations themselves; correlation: the lag-1 correlation of the whitened residuals used in
    the covariance; scale: the chi-square per degree of freedom of the fit (>= 1 applied).
    """

    status: str
    reason: str
    detail: str
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    covariance: np.ndarray | None = None
    rotation_sigma_deg: float = math.nan
    translation_sigma_m: float = math.nan
    associations: int = 0
    points: int = 0
    residual_m: float = math.nan
    planar: bool = False
    pairs: tuple[tuple[int, int], ...] = ()
    correlation: float = 0.0
    scale: float = 1.0

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _not_ok(reason: str, detail: str, planar: bool, **kw: object) -> TrackPose:
    status = "pending" if reason in PENDING_REASONS else "refused"
    return TrackPose(status, reason, detail, planar=planar, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- geometry


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices, skew(a) b = a x b."""
    K = np.zeros((*v.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector w (3,) rad (Rodrigues)."""
    th = float(np.linalg.norm(w))
    K = skew(np.asarray(w, dtype=float))
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) rad of the rotation matrix R."""
    c = float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return v / 2
    if math.pi - th < 1e-6:  # near 180 degrees: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0.0))
        k = int(np.argmax(axis))
        axis[np.arange(3) != k] = np.sign(R[k, np.arange(3) != k] + R[np.arange(3) != k, k]) * axis[np.arange(3) != k]
        return th * axis / np.linalg.norm(axis)
    return th / (2 * math.sin(th)) * v


def weighted_kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) minimising sum w |Q - R P - t|^2 for H point sets: P, Q (H, n, d), w (H, n) >= 0, d = 2
    (rotation in the plane) or 3; returns R (H, d, d) proper rotations and t (H, d)."""
    ws = np.maximum(w.sum(1, keepdims=True), 1e-300)
    cp = (w[..., None] * P).sum(1) / ws
    cq = (w[..., None] * Q).sum(1) / ws
    Pc, Qc = P - cp[:, None], Q - cq[:, None]
    d = P.shape[-1]
    if d == 2:
        s = (w * (Pc[..., 0] * Qc[..., 1] - Pc[..., 1] * Qc[..., 0])).sum(1)
        c = (w * (Pc[..., 0] * Qc[..., 0] + Pc[..., 1] * Qc[..., 1])).sum(1)
        a = np.arctan2(s, c)
        R = np.stack([np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)], -2)
    else:
        M = np.swapaxes(w[..., None] * Pc, 1, 2) @ Qc
        U, _, Vt = np.linalg.svd(M)
        V = np.swapaxes(Vt, -1, -2)
        D = np.tile(np.eye(3), (len(P), 1, 1))
        D[:, 2, 2] = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))  # no reflections
        R = V @ D @ np.swapaxes(U, -1, -2)
    t = cq - (R @ cp[..., None])[..., 0]
    return R, t


def inv_spd(S: np.ndarray) -> np.ndarray:
    """Inverses of (..., d, d) symmetric positive definite matrices, d = 2 or 3, in closed form (adjugate; the
    batched LAPACK call costs ~25x more for 3 x 3 blocks)."""
    if S.shape[-1] == 2:
        a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        det = a * d - b * b
        return np.stack([np.stack([d, -b], -1), np.stack([-b, a], -1)], -2) / det[..., None, None]
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    e, f, i = S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    m00, m01, m02 = e * i - f * f, c * f - b * i, b * f - c * e
    m11, m12, m22 = a * i - c * c, b * c - a * f, a * e - b * b
    det = a * m00 + b * m01 + c * m02
    return np.stack([np.stack([m00, m01, m02], -1), np.stack([m01, m11, m12], -1), np.stack([m02, m12, m22], -1)],
                    -2) / det[..., None, None]


def cholesky_factors(S: np.ndarray) -> tuple[np.ndarray, ...]:
    """The lower-triangular Cholesky factor of S (n, d, d) positive definite, d = 2 or 3, in closed form, as
    its entries (l00, l10, l11[, l20, l21, l22]), each (n,)."""
    l00 = np.sqrt(S[:, 0, 0])
    l10 = S[:, 1, 0] / l00
    l11 = np.sqrt(np.maximum(S[:, 1, 1] - l10**2, 1e-300))
    if S.shape[-1] == 2:
        return l00, l10, l11
    l20 = S[:, 2, 0] / l00
    l21 = (S[:, 2, 1] - l20 * l10) / l11
    l22 = np.sqrt(np.maximum(S[:, 2, 2] - l20**2 - l21**2, 1e-300))
    return l00, l10, l11, l20, l21, l22


def whiten(S: np.ndarray | tuple[np.ndarray, ...], r: np.ndarray) -> np.ndarray:
    """L^-1 r for S = L L^T: S (n, d, d) positive definite or its `cholesky_factors`; r (n, d) or (n, d, k)."""
    f = cholesky_factors(S) if isinstance(S, np.ndarray) else S
    ex = (slice(None),) + (None,) * (r.ndim - 2)
    e0 = r[:, 0] / f[0][ex]
    e1 = (r[:, 1] - f[1][ex] * e0) / f[2][ex]
    if len(f) == 3:
        return np.stack([e0, e1], 1)
    return np.stack([e0, e1, (r[:, 2] - f[3][ex] * e0 - f[4][ex] * e1) / f[5][ex]], 1)


def _embed(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A planar (2, 2), (2,) pose as the 3-D pose about Z."""
    if R.shape == (3, 3):
        return R, t
    R3, t3 = np.eye(3), np.zeros(3)
    R3[:2, :2], t3[:2] = R, t
    return R3, t3


# ---------------------------------------------------------------------------------------------- the window


@dataclass
class _Dense:
    """One agent's tracks over the window as dense arrays: ids (N,), P (T, N, d) m (NaN where absent),
    C (T, N, d, d) m^2 (identity where absent), valid (T, N)."""

    ids: np.ndarray
    P: np.ndarray
    C: np.ndarray
    valid: np.ndarray


def _dense(snaps: list[TrackSnapshot], d: int) -> _Dense:
    T = len(snaps)
    counts = [len(s.ids) for s in snaps]
    if not T or not sum(counts):
        return _Dense(np.zeros(0, np.int64), np.full((T, 0, d), np.nan), np.zeros((T, 0, d, d)), np.zeros((T, 0), bool))
    all_ids = np.concatenate([s.ids for s in snaps])
    ids, col = np.unique(all_ids, return_inverse=True)
    row = np.repeat(np.arange(T), counts)
    P = np.full((T, len(ids), d), np.nan)
    C = np.tile(np.eye(d), (T, len(ids), 1, 1))
    valid = np.zeros((T, len(ids)), bool)
    P[row, col] = np.concatenate([s.positions for s in snaps])[:, :d]
    C[row, col] = np.concatenate([s.covariances for s in snaps])[:, :d, :d]
    valid[row, col] = True
    return _Dense(ids, P, C, valid)


@dataclass
class _Points:
    """Co-observed positions of associated pairs: p (n, d) in A, q (n, d) in B, ca, cb (n, d, d), pair (n,)
    index into the associations, tick (n,) window row."""

    p: np.ndarray
    q: np.ndarray
    ca: np.ndarray
    cb: np.ndarray
    pair: np.ndarray
    tick: np.ndarray


def _points(A: _Dense, B: _Dense, pairs: list[tuple[int, int]]) -> _Points:
    ps, qs, cas, cbs, pi, ti = [], [], [], [], [], []
    for n, (i, j) in enumerate(pairs):
        m = np.nonzero(A.valid[:, i] & B.valid[:, j])[0]
        ps.append(A.P[m, i])
        qs.append(B.P[m, j])
        cas.append(A.C[m, i])
        cbs.append(B.C[m, j])
        pi.append(np.full(len(m), n))
        ti.append(m)
    d = A.P.shape[-1]
    if not ps:
        return _Points(np.zeros((0, d)), np.zeros((0, d)), np.zeros((0, d, d)), np.zeros((0, d, d)),
                       np.zeros(0, int), np.zeros(0, int))
    return _Points(np.concatenate(ps), np.concatenate(qs), np.concatenate(cas), np.concatenate(cbs),
                   np.concatenate(pi), np.concatenate(ti))


def _rotated_cov(R: np.ndarray, ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    return rotate_cov(R, ca) + cb


def _gauss_newton(pts: _Points, R: np.ndarray, t: np.ndarray, iterations: int, final: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Refine (R, t) (d = 2 or 3) on the Mahalanobis cost sum r^T S^-1 r, r = q - R p - t,
    S = R Ca R^T + Cb, by `iterations` Gauss-Newton steps on the whitened residuals L^-1 r (S = L L^T).
    Returns R, t, the information matrix (k, k) of (w, d) at the result (k = 3 planar: w_z, d_x, d_y; else 6),
    the residuals (n, d) and the whitened residuals (n, d); with `final` False the last three are those before
    the last step (one evaluation less, for intermediate rounds)."""
    d = pts.p.shape[1]
    k = 3 if d == 2 else 6
    n = len(pts.p)
    eye = np.broadcast_to(np.eye(d), (n, d, d))
    for it in range(iterations + 1):
        Rp = pts.p @ R.T
        r = pts.q - Rp - t
        f = cholesky_factors(_rotated_cov(R, pts.ca, pts.cb))
        if d == 2:
            jac = np.concatenate([np.stack([Rp[:, 1], -Rp[:, 0]], -1)[:, :, None], -eye], 2)
        else:
            jac = np.concatenate([skew(Rp), -eye], 2)
        e, jw = whiten(f, r), whiten(f, jac).reshape(-1, k)
        H = jw.T @ jw
        if it == iterations:
            break
        try:
            delta = -np.linalg.solve(H + 1e-12 * np.eye(k), jw.T @ e.reshape(-1))
        except np.linalg.LinAlgError:
            break
        if d == 2:
            a = delta[0]
            R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) @ R
            t = t + delta[1:]
        else:
            R = exp_so3(delta[:3]) @ R
            t = t + delta[3:]
        if not final and it == iterations - 1:
            break  # the step taken, the evaluation after it skipped
    return R, t, H, r, e


def _lag1_correlation(pts: _Points, e: np.ndarray) -> float:
    """Pooled lag-1 correlation of whitened residuals of the same pair on consecutive ticks, in [0, 0.95]."""
    return float(np.clip(autocorrelation(pts, e, 1)[0], 0.0, 0.95))


def autocorrelation(pts: _Points, e: np.ndarray, max_lag: int) -> np.ndarray:
    """(max_lag,) pooled correlations of the whitened residuals e (n, d) of the same pair `lag` ticks apart,
    lag = 1 .. max_lag (0 where fewer than 3 such products)."""
    out = np.zeros(max_lag)
    if len(e) < 3:
        return out
    order = np.lexsort((pts.tick, pts.pair))
    pair, tick, ee = pts.pair[order], pts.tick[order], e[order]
    T = int(tick.max()) + 1
    # dense (pairs, ticks, d) residuals, NaN where the pair is not co-observed
    up, pi = np.unique(pair, return_inverse=True)
    X = np.full((len(up), T, e.shape[1]), np.nan)
    X[pi, tick] = ee
    for lag in range(1, max_lag + 1):
        if lag >= T:
            break
        a, b = X[:, :-lag], X[:, lag:]
        ok = np.isfinite(a[..., 0]) & np.isfinite(b[..., 0])
        if ok.sum() < 3:
            continue
        num = float(np.sum(a[ok] * b[ok]))
        den = float(np.sum(a[ok] ** 2 + b[ok] ** 2)) / 2
        out[lag - 1] = num / max(den, 1e-300)
    return out


def _conflicts(ci: np.ndarray, cj: np.ndarray, seen: np.ndarray) -> list[set[int]]:
    """Per candidate, the candidates it cannot be chosen with: same track of A or of B on a common tick
    (`seen` (T, C): the ticks each candidate is co-visible on; a track whose id the other camera re-assigned
    may pair with both ids, one after the other)."""
    s = seen.astype(np.int32)
    overlap = (s.T @ s) > 0
    clash = overlap & ((ci[:, None] == ci[None, :]) | (cj[:, None] == cj[None, :]))
    np.fill_diagonal(clash, False)
    return [set(np.nonzero(row)[0].tolist()) for row in clash]


def _one_to_one(cands: np.ndarray, cost: np.ndarray, conflicts: list[set[int]]) -> list[int]:
    """Greedy one-to-one choice among candidate indices `cands` by increasing cost (`_conflicts`)."""
    out: list[int] = []
    chosen: set[int] = set()
    for c in cands[np.argsort(cost[cands], kind="stable")].tolist():
        if not (conflicts[c] & chosen):
            chosen.add(c)
            out.append(c)
    return out


def _sample_rows(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over range(n) (all if n <= k)."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(int))


def _quad(u: np.ndarray, C: np.ndarray) -> np.ndarray:
    """u^T C u over the leading axes (broadcast) for symmetric C, from its components: numpy's stacked 3 x 3
    products and broadcast einsums are many times slower on these small blocks."""
    d = u.shape[-1]
    out = C[..., 0, 0] * u[..., 0] ** 2
    for i in range(d):
        if i:
            out = out + C[..., i, i] * u[..., i] ** 2
        for j in range(i + 1, d):
            out = out + 2 * C[..., i, j] * (u[..., i] * u[..., j])
    return out


def rotate_cov(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """R C R^T for a stack of symmetric C (..., d, d) and one R (d, d), as two plain matrix products."""
    d = R.shape[0]
    X = (C.reshape(-1, d) @ R.T).reshape(C.shape)  # C R^T
    return (np.swapaxes(X, -1, -2).reshape(-1, d) @ R.T).reshape(C.shape)  # (C R^T)^T R^T = R C R^T


# ---------------------------------------------------------------------------------------------- estimator


def clean_snapshot(s: object) -> TrackSnapshot:
    """`s` itself if it is a TrackSnapshot marked clean (made by `TrackSnapshot.sanitized`), else its sanitized
    copy (anything else: an empty snapshot)."""
    if isinstance(s, TrackSnapshot) and s.clean:
        return s
    return TrackSnapshot.sanitized(getattr(s, "ids", ()), getattr(s, "positions", ()), getattr(s, "covariances", ()))


class TrackPoseEstimator:
    """Windowed co-observations of cameras A and B; robust association (RANSAC over pairs of co-visible tracks)
    + weighted Kabsch/Umeyama on co-observed positions, with a covariance (module docstring).

    Deterministic for the same inputs; work bounded by the config (candidates, hypotheses, ticks)."""

    def __init__(self, config: TrackPoseConfig | None = None, planar: bool = False) -> None:
        self.config = config or TrackPoseConfig()
        self.planar = bool(planar)
        self._ticks: dict[int, tuple[TrackSnapshot, TrackSnapshot]] = {}
        self.last_candidates = 0
        self.last_hypotheses = 0

    @property
    def dim(self) -> int:
        return 2 if self.planar else 3

    def add(self, tick: int, a: TrackSnapshot, b: TrackSnapshot) -> None:
        """Both cameras' tracks at the same grid tick (a tick already held is replaced). Snapshots are
        sanitized (`clean_snapshot`); ticks older than `fit_ticks` before the newest are dropped."""
        try:
            tick = int(tick)
        except (TypeError, ValueError, OverflowError):
            return
        self._ticks[tick] = (clean_snapshot(a), clean_snapshot(b))
        newest = max(self._ticks)
        if len(self._ticks) > self.config.fit_ticks or min(self._ticks) <= newest - self.config.fit_ticks:
            self.forget_before(newest - self.config.fit_ticks + 1)

    def forget_before(self, tick: int) -> None:
        """Drop every co-observation before `tick`."""
        for k in [k for k in self._ticks if k < tick]:
            del self._ticks[k]

    def ticks(self) -> list[int]:
        return sorted(self._ticks)

    def snapshot(self, tick: int) -> tuple[TrackSnapshot, TrackSnapshot] | None:
        return self._ticks.get(tick)

    def estimate(self, prior: tuple[np.ndarray, np.ndarray] | None = None, since: int | None = None) -> TrackPose:
        """The pose from the held co-observations (module docstring), or why there is none. With a `prior`
        (R, t) (an accepted pose), the associations are those the prior's gate admits and the RANSAC search and
        the ambiguity test are skipped: the cheap refinement of a pose already accepted. With `since` (a tick),
        only the co-observations from that tick on are used (evidence independent of what came before)."""
        cfg, planar, d = self.config, self.planar, self.dim
        ticks = self.ticks() if since is None else [k for k in self.ticks() if k >= since]
        if not ticks:
            return _not_ok(NO_DATA, "no co-observations held", planar)
        newest = ticks[-1]
        # Dense arrays on the grid (missing ticks are rows with nothing valid).
        grid = list(range(max(ticks[0], newest - cfg.fit_ticks + 1), newest + 1))
        empty = TrackSnapshot.empty()
        snaps = [self._ticks.get(k, (empty, empty)) for k in grid]  # (grid starts at ticks[0]: `since` holds)
        A, B = _dense([s[0] for s in snaps], d), _dense([s[1] for s in snaps], d)
        w0 = max(0, len(grid) - cfg.window_ticks)
        win = slice(w0, len(grid))
        va, vb = A.valid[win], B.valid[win]
        common = np.einsum("ta,tb->ab", va.astype(np.int32), vb.astype(np.int32))
        ci, cj = np.nonzero(common >= cfg.min_common_ticks)
        if len(ci) < 2:
            return _not_ok(TOO_FEW_ASSOCIATIONS, f"{len(ci)} track pairs co-visible on {cfg.min_common_ticks}+ ticks of "
                           f"the last {cfg.window_ticks}, need 2 for a fit", planar)
        gate = cfg.gate_probability
        # Shape test: the distance walked between sampled ticks (~window / score_ticks apart) is the same in both
        # frames.
        rows = _sample_rows(len(grid) - w0, cfg.score_ticks) + w0
        srow = rows - w0
        sPA, sPB, sCA, sCB = A.P[rows][:, ci], B.P[rows][:, cj], A.C[rows][:, ci], B.C[rows][:, cj]
        sb = A.valid[rows][:, ci] & B.valid[rows][:, cj]
        m = sb[:-1] & sb[1:]
        da, db = np.nan_to_num(sPA[1:] - sPA[:-1]), np.nan_to_num(sPB[1:] - sPB[:-1])
        na, nb = np.linalg.norm(da, axis=-1), np.linalg.norm(db, axis=-1)
        ua, ub = da / np.maximum(na, 1e-9)[..., None], db / np.maximum(nb, 1e-9)[..., None]
        var = _quad(ua, sCA[1:] + sCA[:-1]) + _quad(ub, sCB[1:] + sCB[:-1]) + MIN_VAR
        z2 = np.where(m, (na - nb) ** 2 / var, 0.0).sum(0)
        ok_shape = z2 <= chi2_quantile_int(gate, m.sum(0))
        if ok_shape.sum() > cfg.max_candidates:  # keep those co-visible longest
            order = np.argsort(-np.where(ok_shape, common[ci, cj], -1), kind="stable")
            ok_shape = np.zeros(len(ci), bool)
            ok_shape[order[: cfg.max_candidates]] = True
        ci, cj = ci[ok_shape], cj[ok_shape]
        PA, PB, CA, CB = A.P[win][:, ci], B.P[win][:, cj], A.C[win][:, ci], B.C[win][:, cj]  # (T, C, d[, d])
        both = va[:, ci] & vb[:, cj]
        self.last_candidates = len(ci)
        if len(ci) < 2:
            return _not_ok(TOO_FEW_ASSOCIATIONS, f"{len(ci)} co-visible track pairs keep their shape in both views, "
                           "need 2 for a fit", planar)
        conflicts = _conflicts(ci, cj, both)
        scored: list[tuple[int, int, list[int]]] = []
        Rh = th = np.zeros(0)
        best_n = 0
        if prior is None:
            # Pair-of-pairs distance test and hypothesis scores on the sampled ticks.
            ua, ia = np.unique(ci, return_inverse=True)
            ub, ib = np.unique(cj, return_inverse=True)
            sPa, sPb = np.nan_to_num(A.P[rows][:, ua]), np.nan_to_num(B.P[rows][:, ub])  # (S, N, d), candidates' tracks
            sCa, sCb = A.C[rows][:, ua], B.C[rows][:, ub]
            sva, svb = A.valid[rows][:, ua], B.valid[rows][:, ub]
            DA = sPa[:, :, None] - sPa[:, None, :]
            DB = sPb[:, :, None] - sPb[:, None, :]
            nA, nB = np.linalg.norm(DA, axis=-1), np.linalg.norm(DB, axis=-1)
            uA, uB = DA / np.maximum(nA, 1e-9)[..., None], DB / np.maximum(nB, 1e-9)[..., None]
            varA = _quad(uA, sCa[:, :, None]) + _quad(uA, sCa[:, None, :])
            varB = _quad(uB, sCb[:, :, None]) + _quad(uB, sCb[:, None, :])
            mA = sva[:, :, None] & sva[:, None, :]
            mB = svb[:, :, None] & svb[:, None, :]
            ix, jx = np.ix_(ia, ia), np.ix_(ib, ib)
            mm = mA[:, ix[0], ix[1]] & mB[:, jx[0], jx[1]]  # (S, C, C)
            z2 = np.where(mm, (nA[:, ix[0], ix[1]] - nB[:, jx[0], jx[1]]) ** 2
                          / (varA[:, ix[0], ix[1]] + varB[:, jx[0], jx[1]] + MIN_VAR), 0.0).sum(0)
            dof = mm.sum(0)
            distinct = (ci[:, None] != ci[None, :]) & (cj[:, None] != cj[None, :])
            compatible = distinct & (dof >= 2) & (z2 <= chi2_quantile_int(gate, dof))
            c1, c2 = np.nonzero(np.triu(compatible, 1))
            if len(c1) == 0:
                return _not_ok(TOO_FEW_ASSOCIATIONS, f"no two of {len(ci)} candidate track pairs keep their distance in "
                               "both views", planar)
            if len(c1) > cfg.max_hypotheses:
                pick = np.sort(np.random.default_rng(cfg.seed).choice(len(c1), cfg.max_hypotheses, replace=False))
                c1, c2 = c1[pick], c2[pick]
            self.last_hypotheses = len(c1)
            # Minimal fits: both pairs' positions over the window, weighted by their (isotropic) precision.
            isoA = np.trace(CA, axis1=-2, axis2=-1) / d
            isoB = np.trace(CB, axis1=-2, axis2=-1) / d
            wts = np.where(both, 1.0 / (isoA + isoB + MIN_VAR), 0.0)  # (T, C)
            Ph = np.concatenate([np.nan_to_num(PA[:, c1]), np.nan_to_num(PA[:, c2])], 0).transpose(1, 0, 2)
            Qh = np.concatenate([np.nan_to_num(PB[:, c1]), np.nan_to_num(PB[:, c2])], 0).transpose(1, 0, 2)
            Wh = np.concatenate([wts[:, c1], wts[:, c2]], 0).T
            Rh, th = weighted_kabsch(Ph, Qh, Wh)  # (H, d, d), (H, d)
            # Scores: candidates whose sampled positions fit the hypothesis (isotropic bound of the covariances).
            sP, sQ, sm = np.nan_to_num(PA[srow]), np.nan_to_num(PB[srow]), both[srow]  # (S, C, d)
            lmax = np.trace(CA[srow] + CB[srow], axis1=-2, axis2=-1) + MIN_VAR  # (S, C): bounds the largest eigenvalue
            e2 = np.zeros((len(Rh), *sm.shape))  # (H, S, C): squared residual of each hypothesis, candidate, tick
            for i in range(d):
                ri = sQ[None, ..., i] - th[:, None, None, i]
                for j in range(d):
                    ri = ri - Rh[:, None, None, i, j] * sP[None, ..., j]
                e2 += ri**2
            e2 = np.where(sm[None], e2 / lmax[None], 0.0).sum(1)  # (H, C)
            mdof = d * sm.sum(0)  # (C,)
            fits = (mdof[None] >= d) & (e2 <= chi2_quantile_int(gate, mdof)[None])
            raw = fits.sum(1)
            top = np.argsort(-raw, kind="stable")[: min(8, len(raw))]
            scored = []
            for h in top:
                chosen = _one_to_one(np.nonzero(fits[h])[0], e2[h] / np.maximum(mdof, 1), conflicts)
                scored.append((len(chosen), int(h), chosen))
            scored.sort(key=lambda s: (-s[0], s[1]))
            best_n, best_h, chosen = scored[0]
            R, t = Rh[best_h], th[best_h]
        else:
            R, t = np.asarray(prior[0], dtype=float)[:d, :d], np.asarray(prior[1], dtype=float)[:d]
        # Refinement on every co-observation of the associated tracks, re-associating with the full covariances.
        def regate(R: np.ndarray, t: np.ndarray, rho: float) -> list[tuple[int, int]]:
            shrink = (1 - rho) / (1 + rho)
            S = _rotated_cov(R, CA.reshape(-1, d, d), CB.reshape(-1, d, d)).reshape(CA.shape)
            rr = np.nan_to_num(PB - PA @ R.T - t)
            m2 = np.where(both, _quad(rr, inv_spd(S)), 0.0).sum(0) * shrink
            n_dof = np.maximum(d * both.sum(0) * shrink, 1.0)
            good = np.nonzero(m2 <= np.array([chi2_quantile_cached(gate, float(v)) for v in n_dof]))[0]
            return [(int(ci[c]), int(cj[c])) for c in _one_to_one(good, m2 / n_dof, conflicts)]

        rho, H, r, e = 0.0, np.eye(3 if planar else 6), np.zeros((0, d)), np.zeros((0, d))
        pairs = [(int(ci[c]), int(cj[c])) for c in chosen] if prior is None else regate(R, t, 0.0)
        pts, steps, fresh = _points(A, B, pairs), 0, True
        for _ in range(cfg.refine_iterations):
            if len(pts.p) < d + 1:
                break
            R, t, H, r, e = _gauss_newton(pts, R, t, 1, final=False)
            steps, fresh = steps + 1, False
            rho = _lag1_correlation(pts, e)
            new = regate(R, t, rho)
            if sorted(new) == sorted(pairs):
                break
            pairs, fresh = new, True
            pts = _points(A, B, pairs)
        if len(pts.p) >= d + 1:  # converge on the final associations (two steps at least), the information there
            R, t, H, r, e = _gauss_newton(pts, R, t, 1 if fresh else max(0, 2 - steps))
            # Positions of an associated pair that do not fit (the fit window reaches further back than the
            # association window: an id the tracker later gave to someone else) leave the fit; the gate scales
            # with the median residual so that uniformly underestimated covariances do not empty it.
            e2p = np.sum(e**2, 1)
            level = max(1.0, float(np.median(e2p)) / chi2_quantile_cached(0.5, d))
            keep = e2p <= chi2_quantile_cached(gate, d) * level
            # (a handful beyond the gate is what a true fit leaves: refit only for more, the work is bounded)
            if (~keep).sum() > max(3, 0.005 * len(keep)) and keep.sum() >= d + 1:
                pts = _Points(pts.p[keep], pts.q[keep], pts.ca[keep], pts.cb[keep], pts.pair[keep], pts.tick[keep])
                R, t, H, r, e = _gauss_newton(pts, R, t, 1)
            rho = _lag1_correlation(pts, e)
        id_pairs = tuple((int(A.ids[i]), int(B.ids[j])) for i, j in sorted(pairs))
        n_pts = len(pts.p)
        k = 3 if planar else 6
        dof_fit = max(d * n_pts - k, 1)
        scale = max(1.0, float(np.sum(e**2)) / dof_fit) if n_pts else 1.0
        common_kw = dict(associations=len(pairs), points=n_pts, pairs=id_pairs, correlation=rho, scale=scale,
                         residual_m=float(np.sqrt(np.mean(np.sum(r**2, 1)))) if n_pts else math.nan)
        if len(pairs) < cfg.min_associations:
            return _not_ok(TOO_FEW_ASSOCIATIONS, f"{len(pairs)} track pairs associated, need {cfg.min_associations} "
                           "(the minimal fit's two and one that confirms it)", planar, **common_kw)
        if n_pts < cfg.min_points:
            return _not_ok(TOO_FEW_POINTS, f"{n_pts} co-observed positions, need {cfg.min_points}", planar, **common_kw)
        # A conflicting explanation that explains nearly as much: refuse rather than pick.
        best_set = set(pairs)
        for n_alt, h, alt in scored[1:]:
            alt_set = {(int(ci[c]), int(cj[c])) for c in alt}
            # the same explanation seen through other ids shares most of its pairs with the final set
            if n_alt >= max(cfg.ambiguity_ratio * best_n, 2) and len(alt_set & best_set) < len(alt_set) / 2:
                dw = float(np.degrees(np.linalg.norm(log_so3(_embed(Rh[h], th[h])[0].T @ _embed(R, t)[0]))))
                return _not_ok(AMBIGUOUS, f"a conflicting association explains {n_alt} pairs against {best_n} "
                               f"(rotation {dw:.1f} deg apart)", planar, **common_kw)
        # Inverse of the information by its eigen-decomposition: a direction it does not constrain (relative
        # eigenvalue at rounding level) has no finite variance, whatever LAPACK's inverse returns for it.
        lam, vec = np.linalg.eigh(0.5 * (H + H.T)) if np.all(np.isfinite(H)) else (np.zeros(k), np.eye(k))
        if lam[0] > 1e-9 * max(float(lam[-1]), 1e-300):
            cov_k = (vec / lam) @ vec.T * scale * (1 + rho) / (1 - rho)
        else:
            cov_k = np.full((k, k), np.inf)
        cov = np.zeros((6, 6))
        idx = [2, 3, 4] if planar else list(range(6))
        cov[np.ix_(idx, idx)] = cov_k
        if np.all(np.isfinite(cov)):
            rot_sig = math.degrees(math.sqrt(max(float(np.linalg.eigvalsh(cov[:3, :3])[-1]), 0.0)))
            tr_sig = math.sqrt(max(float(np.linalg.eigvalsh(cov[3:, 3:])[-1]), 0.0))
        else:  # a singular information matrix: some direction is not determined at all
            rot_sig = tr_sig = math.inf
        common_kw.update(rotation_sigma_deg=rot_sig, translation_sigma_m=tr_sig)
        if not (np.all(np.isfinite(cov)) and rot_sig <= cfg.max_rotation_sigma_deg and tr_sig <= cfg.max_translation_sigma_m):
            return _not_ok(DEGENERATE_MOTION, f"the co-observed motion leaves the pose undetermined: rotation sigma "
                           f"{rot_sig:.2f} deg (max {cfg.max_rotation_sigma_deg}), translation sigma {tr_sig:.3f} m "
                           f"(max {cfg.max_translation_sigma_m})", planar, **common_kw)
        R3, t3 = _embed(R, t)
        return TrackPose("ok", "", f"{len(pairs)} pedestrians seen by both cameras, {n_pts} co-observed positions, "
                         f"rotation sigma {rot_sig:.2f} deg, translation sigma {tr_sig:.3f} m", R3, t3, cov,
                         planar=planar, **common_kw)  # type: ignore[arg-type]
