"""ego.pose.from_tracks on synthetic crowds: pure arrays, a known pose, covariance-scaled noise.

Camera A's frame is OpenCV's (x right, y down, z forward); the pedestrians' tracked points walk on a level plane
0.6 m below the cameras' height, 4-10 m in front of A; camera B at the known pose X_B = R X_A + t sees the same
people. Position noise follows the depth model (sigma = 0.01 + 0.0015 z^2 m along the ray, 2 px across it at
460 px focal length), drawn from exactly the covariance each track reports.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from ego.pose.from_tracks import (
    AMBIGUOUS,
    DEGENERATE_MOTION,
    PENDING_REASONS,
    REFUSED_REASONS,
    PoseMonitor,
    TrackPoseConfig,
    TrackPoseEstimator,
    TrackSnapshot,
    exp_so3,
    log_so3,
)
from ego.pose.track_monitor import joint_statistic, pair_terms
from shared.errors import ConfigError


def depth_cov(X: np.ndarray) -> np.ndarray:
    """(n, 3, 3) m^2: the depth model's covariance of camera-frame points X (n, 3)."""
    r = np.linalg.norm(X, axis=1)
    u = X / r[:, None]
    lateral = 2.0 / 460.0 * r
    along = 0.01 + 0.0015 * X[:, 2] ** 2
    return lateral[:, None, None] ** 2 * np.eye(3) + (along**2 - lateral**2)[:, None, None] * np.einsum("ni,nj->nij", u, u)


def pan(deg: float) -> np.ndarray:
    """Rotation about the camera's y axis (a level camera turning left/right)."""
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def crowd(rng: np.random.Generator, n: int, T: int, centre: tuple[float, float, float] = (0.0, 0.6, 7.0)) -> np.ndarray:
    """(T, n, 3) camera-A positions of n random walkers at about 0.8-1.5 m/s, kept within 3.5 m of `centre`."""
    c = np.array(centre)
    p = c + rng.uniform(-3, 3, (n, 3)) * np.array([1.0, 0.0, 1.0])
    p[:, 1] += rng.normal(0, 0.05, n)
    heading, speed = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.8, 1.5, n)
    out = np.zeros((T, n, 3))
    for k in range(T):
        heading += rng.normal(0, 0.15, n)
        far = np.linalg.norm((p - c)[:, [0, 2]], axis=1) > 3.5
        heading[far] = np.arctan2(c[2] - p[far, 2], c[0] - p[far, 0])
        p = p + 0.4 * speed[:, None] * np.stack([np.cos(heading), np.zeros(n), np.sin(heading)], 1)
        out[k] = p
    return out


def observe(rng: np.random.Generator, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    C = depth_cov(X)
    return X + np.einsum("nij,nj->ni", np.linalg.cholesky(C), rng.normal(size=X.shape)), C


def snapshots(rng: np.random.Generator, world_a: np.ndarray, world_b: np.ndarray, R: np.ndarray, t: np.ndarray,
              ids_a: np.ndarray, ids_b: np.ndarray) -> list[tuple[TrackSnapshot, TrackSnapshot]]:
    """Per tick, A's view of `world_a` (T, na, 3) and B's of `world_b` (T, nb, 3) (both in A's frame)."""
    out = []
    for k in range(len(world_a)):
        pa, ca = observe(rng, world_a[k])
        pb, cb = observe(rng, world_b[k] @ R.T + t)
        out.append((TrackSnapshot(ids_a.astype(np.int64), pa, ca), TrackSnapshot(ids_b.astype(np.int64), pb, cb)))
    return out


def scene(seed: int, shared: int = 8, only: int = 3, T: int = 40, yaw: float = 90.0,
          t: tuple[float, float, float] = (6.0, 0.0, 6.0)):
    """`shared` pedestrians both see, `only` more that only A sees and `only` that only B sees; ids unrelated."""
    rng = np.random.default_rng(seed)
    R, tt = pan(yaw), np.array(t)
    W = crowd(rng, shared + 2 * only, T)
    a_cols = list(range(shared + only))
    b_cols = list(range(shared)) + list(range(shared + only, shared + 2 * only))
    ids_a = rng.permutation(1000)[: len(a_cols)]
    ids_b = rng.permutation(1000)[: len(b_cols)] + 5000
    truth_pairs = {(int(ids_a[k]), int(ids_b[k])) for k in range(shared)}
    return snapshots(rng, W[:, a_cols], W[:, b_cols], R, tt, ids_a, ids_b), R, tt, truth_pairs


def error_vector(pose, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(6,) (rotation vector rad, translation m) of the estimate against truth, in the covariance's convention."""
    return np.concatenate([log_so3(pose.R @ R.T), pose.t - t])


def feed(est: TrackPoseEstimator, snaps, start: int = 0) -> None:
    for k, (a, b) in enumerate(snaps):
        est.add(start + k, a, b)


def test_recovers_the_pose_within_its_sigma_over_many_seeds() -> None:
    nees, seeds, missed = [], range(12), 0
    for seed in seeds:
        snaps, R, t, truth_pairs = scene(seed)
        est = TrackPoseEstimator()
        feed(est, snaps)
        pose = est.estimate()
        assert pose.ok, (seed, pose.reason, pose.detail)
        assert set(pose.pairs) <= truth_pairs, seed  # no distractor, no wrong pairing
        missed += len(truth_pairs - set(pose.pairs))
        assert pose.covariance is not None and pose.covariance.shape == (6, 6)
        e = error_vector(pose, R, t)
        nees.append(float(e @ np.linalg.solve(pose.covariance, e)))
    # each gate passes a true pair with probability 0.999: of 96 shared pedestrians nearly all are found
    assert missed <= 3, missed
    # calibrated: the summed normalised errors are chi-square with 6 dof per seed
    assert sum(nees) <= chi2.ppf(0.999, 6 * len(seeds)), nees
    assert sum(nees) >= chi2.ppf(0.001, 6 * len(seeds)), nees  # and not grossly pessimistic


def test_ids_that_change_mid_window_are_still_associated() -> None:
    snaps, R, t, _ = scene(3, T=40)
    est = TrackPoseEstimator()
    for k, (a, b) in enumerate(snaps):
        if k >= 20:  # A's tracker restarts every track with new ids halfway through
            a = TrackSnapshot(a.ids + 100000, a.positions, a.covariances)
        est.add(k, a, b)
    pose = est.estimate()
    assert pose.ok, pose.detail
    assert pose.covariance is not None
    e = error_vector(pose, R, t)
    assert float(e @ np.linalg.solve(pose.covariance, e)) <= chi2.ppf(0.999, 6)


def test_a_single_straight_walker_is_not_accepted() -> None:
    rng = np.random.default_rng(0)
    T = 30
    walk = np.array([-2.0, 0.6, 6.0]) + np.outer(0.4 * 1.2 * np.arange(T), [1.0, 0.0, 0.2])
    snaps = snapshots(rng, walk[:, None], walk[:, None], pan(90), np.array([6.0, 0.0, 6.0]), np.array([1]), np.array([2]))
    est = TrackPoseEstimator()
    feed(est, snaps)
    pose = est.estimate()
    assert pose.status == "pending" and pose.reason in PENDING_REASONS and pose.R is None


def test_walkers_on_one_straight_line_are_degenerate() -> None:
    # four people walking single file along one line: rotation about that line is undetermined
    rng = np.random.default_rng(1)
    T = 30
    base = np.array([-3.0, 0.6, 6.0]) + np.outer(0.4 * 1.2 * np.arange(T), [1.0, 0.0, 0.3])
    world = np.stack([base + g * np.array([1.0, 0.0, 0.3]) for g in (0.0, 1.5, 3.0, 4.5)], 1)
    snaps = snapshots(rng, world, world, pan(90), np.array([6.0, 0.0, 6.0]), np.arange(4), np.arange(4) + 10)
    est = TrackPoseEstimator()
    feed(est, snaps)
    pose = est.estimate()
    assert not pose.ok
    assert pose.reason in (DEGENERATE_MOTION, AMBIGUOUS), pose.detail
    # noise-free and tiny covariances: the rotation about the line is still not determined at all
    est = TrackPoseEstimator()
    tiny = np.tile(1e-12 * np.eye(3), (4, 1, 1))
    for k in range(T):
        a = TrackSnapshot(np.arange(4), world[k], tiny)
        est.add(k, a, TrackSnapshot(np.arange(4) + 10, world[k] @ pan(90).T + np.array([6.0, 0.0, 6.0]), tiny))
    pose = est.estimate()
    assert pose.reason == DEGENERATE_MOTION and pose.rotation_sigma_deg == math.inf, pose.detail


def test_unrelated_track_sets_are_never_accepted() -> None:
    accepted = []
    for seed in range(15):
        rng = np.random.default_rng(100 + seed)
        T = 40
        wa, wb = crowd(rng, 8, T), crowd(rng, 8, T)  # two different crowds
        snaps = snapshots(rng, wa, wb, pan(120), np.array([5.0, 0.0, 8.0]), np.arange(8), np.arange(8) + 50)
        est = TrackPoseEstimator()
        feed(est, snaps)
        pose = est.estimate()
        assert pose.status in ("pending", "refused") and pose.reason in PENDING_REASONS + REFUSED_REASONS
        accepted.append(pose.ok)
    assert not any(accepted)


def test_planar_mode_on_ground_frame_tracks() -> None:
    nees = []
    for seed in range(6):
        rng = np.random.default_rng(200 + seed)
        T, n = 40, 7
        W = crowd(rng, n, T)[..., [0, 2, 1]] * np.array([1.0, 1.0, 0.0])  # ground frame: X, Y on the plane, Z = 0
        yaw = math.radians(140.0)
        R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        t = np.array([3.0, -9.0, 0.0])
        est = TrackPoseEstimator(planar=True)
        for k in range(T):
            cov = np.tile(np.diag([0.15**2, 0.15**2, 1e-6]), (n, 1, 1))
            pa = W[k] + rng.normal(0, 0.15, (n, 3)) * np.array([1, 1, 0])
            pb = W[k] @ R.T + t + rng.normal(0, 0.15, (n, 3)) * np.array([1, 1, 0])
            est.add(k, TrackSnapshot(np.arange(n), pa, cov), TrackSnapshot(np.arange(n) + 7, pb, cov))
        pose = est.estimate()
        assert pose.ok and pose.planar, pose.detail
        assert pose.R is not None and pose.t is not None and pose.covariance is not None
        assert np.allclose(pose.R[2], [0, 0, 1]) and pose.t[2] == 0.0
        assert np.all(pose.covariance[[0, 1, 5]] == 0)
        e = error_vector(pose, R, t)[[2, 3, 4]]
        nees.append(float(e @ np.linalg.solve(pose.covariance[2:5, 2:5], e)))
    assert sum(nees) <= chi2.ppf(0.999, 3 * len(nees)), nees


def monitor_run(seed: int, T: int, turn_tick: int | None, turn_deg: float):
    """PoseMonitor over a long crowd run; B turns (pans) by turn_deg about its own centre at turn_tick.
    Returns the statuses and the true pose before and after."""
    rng = np.random.default_rng(seed)
    R, t = pan(90), np.array([6.0, 0.0, 6.0])
    W = crowd(rng, 9, T)
    mon = PoseMonitor()
    statuses = []
    R2, t2 = pan(turn_deg) @ R, pan(turn_deg) @ t  # X_B' = Rturn X_B
    for k in range(T):
        Rk, tk = (R2, t2) if turn_tick is not None and k >= turn_tick else (R, t)
        pa, ca = observe(rng, W[k])
        pb, cb = observe(rng, W[k] @ Rk.T + tk)
        statuses.append(mon.step(k, TrackSnapshot(np.arange(9), pa, ca), TrackSnapshot(np.arange(9) + 20, pb, cb),
                                 reference=(R, t)))
    return statuses, (R, t), (R2, t2)


def test_monitor_notices_a_5_degree_turn_and_re_accepts() -> None:
    turn = 60
    st, (R, t), (R2, t2) = monitor_run(7, 130, turn, 5.0)
    first_ok = next(k for k, s in enumerate(st) if s.state == "ok")
    assert first_ok < turn
    assert all(s.state == "ok" for s in st[first_ok:turn])  # no false alarm before the turn
    assert st[turn - 1].reference_agrees is True  # the true pose fits before the turn
    changed = next(k for k in range(turn, len(st)) if st[k].state == "changed")
    assert changed - turn <= 10  # noticed within 4 s
    back = next(k for k in range(changed, len(st)) if st[k].accepted_now)
    pose = st[back].pose
    assert pose is not None and pose.ok
    e = error_vector(pose, R2, t2)
    assert float(e @ np.linalg.solve(pose.covariance, e)) <= chi2.ppf(0.999, 6)  # the new pose, not the old
    assert st[-1].reference_agrees is False  # the old (reference) pose no longer fits


def test_monitor_raises_no_alarm_on_a_steady_run() -> None:
    st, _, _ = monitor_run(11, 400, None, 0.0)
    first_ok = next(k for k, s in enumerate(st) if s.state == "ok")
    alarms = sum(1 for s in st[first_ok:] if s.state == "changed")
    # false_alarm_rate 1e-4 per tick: P(any alarm in 400 ticks) ~ 0.04
    assert alarms == 0
    assert sum(s.refined_now for s in st) >= 1  # the pose is refined as evidence accumulates
    assert all(s.reference_agrees is not False for s in st[first_ok + 5:])


def test_the_joint_window_statistic_is_chi_square_with_the_pose_error_shared_by_every_term() -> None:
    # an accepted pose's error is one draw from its covariance, the same in every pair and tick of a window;
    # over 2000 windows (5 pairs x 5 ticks, 75 degrees of freedom) the joint statistic must be the chi-square
    # its threshold assumes. Summing each term's own statistic counts the shared error once per term: it is
    # the same on average, but over the 1 % quantile ten times as often (a steady camera declared moved).
    rng = np.random.default_rng(7)
    R, t = pan(90), np.array([6.0, 0.0, 6.0])
    T, n = 5, 5
    W = crowd(rng, n, T)
    sd = np.array([math.radians(0.3)] * 3 + [0.04] * 3)
    P = np.corrcoef(rng.normal(size=(6, 12))) * np.outer(sd, sd)
    pairs = tuple((k, 100 + k) for k in range(n))
    joint, summed = [], []
    for _ in range(2000):
        e = np.linalg.cholesky(P) @ rng.normal(size=6)
        pose = (exp_so3(e[:3]) @ R, t + e[3:])
        noise, jr, jj, each = 0.0, np.zeros(6), np.zeros((6, 6)), 0.0
        for k in range(T):
            pa, ca = observe(rng, W[k])
            pb, cb = observe(rng, W[k] @ R.T + t)
            _, v, terms = pair_terms(pose, TrackSnapshot(np.arange(n), pa, ca), TrackSnapshot(np.arange(n) + 100, pb, cb),
                                     pairs, False, P)
            assert terms.jr is not None and terms.jj is not None
            noise, jr, jj, each = noise + terms.noise.sum(), jr + terms.jr.sum(0), jj + terms.jj.sum(0), each + v.sum()
        joint.append(joint_statistic(noise, jr, jj, P))
        summed.append(each)
    dof = 3 * n * T
    q = chi2.ppf(0.99, dof)
    assert abs(np.mean(joint) - dof) < 2.0, np.mean(joint)
    assert 0.004 <= np.mean(np.array(joint) > q) <= 0.018, np.mean(np.array(joint) > q)  # 1 %: binomial +-3.6 sd
    assert np.mean(np.array(summed) > q) > 0.05


def test_estimate_is_deterministic() -> None:
    snaps, _, _, _ = scene(5)
    poses = []
    for _ in range(2):
        est = TrackPoseEstimator()
        feed(est, snaps)
        poses.append(est.estimate())
    assert poses[0].ok and poses[0].R is not None and poses[0].covariance is not None
    assert np.array_equal(poses[0].R, poses[1].R)  # type: ignore[arg-type]
    assert np.array_equal(poses[0].covariance, poses[1].covariance)  # type: ignore[arg-type]


def test_hostile_inputs_do_not_raise() -> None:
    est, mon = TrackPoseEstimator(), PoseMonitor()
    odd = [
        TrackSnapshot.empty(),
        TrackSnapshot(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))),
        TrackSnapshot(np.array([1, 2]), np.zeros((3, 3)), np.zeros((2, 3, 3))),  # mismatched lengths
        TrackSnapshot(np.array([1]), np.zeros((1, 2)), np.zeros((1, 3, 3))),  # 2-D positions
        TrackSnapshot(np.array([1, 1, 2]), np.ones((3, 3)), np.tile(np.eye(3), (3, 1, 1))),  # repeated ids
        TrackSnapshot(np.array([5]), np.array([[np.nan, 0, 1]]), np.eye(3)[None]),  # non-finite
        TrackSnapshot(np.array([7]), np.ones((1, 3)), np.zeros((1, 3, 3))),  # zero covariance
        TrackSnapshot(np.array([8]), np.ones((1, 3)), -np.eye(3)[None]),  # not positive definite
        TrackSnapshot(np.array(["x"]), np.ones((1, 3)), np.eye(3)[None]),  # not integer ids
    ]
    for k in range(30):
        a, b = odd[k % len(odd)], odd[(k * 7 + 3) % len(odd)]
        est.add(k, a, b)
        p = est.estimate()
        assert p.status in ("ok", "pending", "refused")
        s = mon.step(k, a, b, reference=(np.eye(3), np.zeros(3)) if k % 2 else (np.zeros((2, 2)), np.zeros(1)))
        assert s.state in ("searching", "ok", "changed")
    est.forget_before(10**9)
    assert est.estimate().reason == "no_data"
    clean = TrackSnapshot.sanitized([1, 1, 2], np.ones((3, 3)), np.tile(np.eye(3), (3, 1, 1)))
    assert clean.ids.tolist() == [1, 2]


def test_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="window_ticks"):
        TrackPoseConfig(window_ticks=1)
    with pytest.raises(ConfigError, match="fit_ticks"):
        TrackPoseConfig(window_ticks=30, fit_ticks=20)


def test_refinement_from_a_prior_agrees_with_the_search() -> None:
    snaps, R, t, truth_pairs = scene(4)
    est = TrackPoseEstimator()
    feed(est, snaps)
    found = est.estimate()
    assert found.ok and found.R is not None and found.t is not None and found.covariance is not None
    refined = est.estimate(prior=(found.R, found.t))
    assert refined.ok and set(refined.pairs) == set(found.pairs)
    assert refined.R is not None and refined.t is not None
    d = np.concatenate([log_so3(refined.R @ found.R.T), refined.t - found.t])
    assert float(d @ np.linalg.solve(found.covariance, d)) < 0.1  # the same optimum, well inside its sigma


def test_two_tracks_swapping_ids_are_not_a_moved_camera() -> None:
    rng = np.random.default_rng(21)
    T, n = 160, 9
    R, t = pan(90), np.array([6.0, 0.0, 6.0])
    W = crowd(rng, n, T)
    mon = PoseMonitor()
    states = []
    for k in range(T):
        ids_b = np.arange(n) + 20
        if k >= 90:  # B's tracker swaps the ids of two people (they crossed)
            ids_b[[0, 1]] = ids_b[[1, 0]]
        pa, ca = observe(rng, W[k])
        pb, cb = observe(rng, W[k] @ R.T + t)
        states.append(mon.step(k, TrackSnapshot(np.arange(n), pa, ca), TrackSnapshot(ids_b, pb, cb)).state)
    first_ok = states.index("ok")
    assert first_ok < 90 and all(s == "ok" for s in states[first_ok:])
    assert mon.pose is not None and (0, 20) not in mon.pose.pairs and (0, 21) in mon.pose.pairs  # re-associated


def test_planar_monitor_notices_a_turn_about_the_ground_normal() -> None:
    rng = np.random.default_rng(31)
    T, n, turn = 120, 8, 60
    W = crowd(rng, n, T)[..., [0, 2, 1]] * np.array([1.0, 1.0, 0.0])

    def rz(deg: float) -> np.ndarray:
        a = math.radians(deg)
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    R, t = rz(150.0), np.array([3.5, 13.0, 0.0])  # the crowd ~7 m in front of B too
    R2, t2 = rz(5.0) @ R, rz(5.0) @ t
    cov = np.tile(np.diag([0.1**2, 0.1**2, 0.0]), (n, 1, 1))
    mon = PoseMonitor(planar=True)
    st = []
    for k in range(T):
        Rk, tk = (R2, t2) if k >= turn else (R, t)
        pa = W[k] + rng.normal(0, 0.1, (n, 3)) * np.array([1, 1, 0])
        pb = W[k] @ Rk.T + tk + rng.normal(0, 0.1, (n, 3)) * np.array([1, 1, 0])
        st.append(mon.step(k, TrackSnapshot(np.arange(n), pa, cov), TrackSnapshot(np.arange(n) + 9, pb, cov)))
    first_ok = next(k for k, s in enumerate(st) if s.state == "ok")
    assert first_ok < turn and all(s.state == "ok" for s in st[first_ok:turn])
    changed = next(k for k in range(turn, T) if st[k].state == "changed")
    back = next(k for k in range(changed, T) if st[k].accepted_now)
    pose = st[back].pose
    assert pose is not None and pose.planar and pose.R is not None and pose.covariance is not None
    e = error_vector(pose, R2, t2)[[2, 3, 4]]
    assert float(e @ np.linalg.solve(pose.covariance[2:5, 2:5], e)) <= chi2.ppf(0.999, 3)


def realistic_run(seed: int, T: int, turn_tick: int | None, turn_deg: float, *, n: int = 9, churn_every: int = 0,
                  iso_std: float | None = None, centre_in_b: float | None = None):
    """PoseMonitor over a crowd run as a tracker reports it. At `turn_tick` B turns by `turn_deg` and, as a real
    tracker whose detections jump past its gate, drops every track: B sees nobody for 3 ticks (new tracks are
    confirmed after a few hits), then everyone under new ids. With `churn_every`, every that many ticks one
    walker (in turn) leaves both views for 10 ticks and comes back under new ids in both (people leaving and
    re-entering, id changes). `iso_std` (m): isotropic noise instead of the depth model; `centre_in_b` (m): B
    placed this far from the crowd's centre (else the 90-degree pose at (6, 0, 6)). Returns the statuses and the
    true pose before and after the turn."""
    rng = np.random.default_rng(seed)
    R = pan(90)
    t = np.array([6.0, 0.0, 6.0]) if centre_in_b is None else np.array([0.0, 0.6, centre_in_b]) - R @ np.array([0.0, 0.6, 7.0])
    W = crowd(rng, n, T)
    R2, t2 = pan(turn_deg) @ R, pan(turn_deg) @ t
    ids_a, ids_b = np.arange(n), np.arange(n) + 100
    away: dict[int, int] = {}  # walker -> tick it comes back
    mon, statuses, fresh = PoseMonitor(), [], 1000
    for k in range(T):
        after = turn_tick is not None and k >= turn_tick
        Rk, tk = (R2, t2) if after else (R, t)
        if turn_tick is not None and k == turn_tick:
            ids_b = ids_b + 10000
        if churn_every and k % churn_every == 0 and k:
            away[(k // churn_every) % n] = k + 10
        for w, back in list(away.items()):
            if k == back:
                ids_a[w], ids_b[w], fresh = fresh, fresh + 50000, fresh + 1
                del away[w]
        seen = np.array([w not in away for w in range(n)])
        if iso_std is None:
            pa, ca = observe(rng, W[k])
            pb, cb = observe(rng, W[k] @ Rk.T + tk)
        else:
            ca = cb = np.tile(iso_std**2 * np.eye(3), (n, 1, 1))
            pa = W[k] + rng.normal(0, iso_std, (n, 3))
            pb = W[k] @ Rk.T + tk + rng.normal(0, iso_std, (n, 3))
        if after and k < turn_tick + 3:  # type: ignore[operator]
            seen_b = np.zeros(n, bool)
        else:
            seen_b = seen
        statuses.append(mon.step(k, TrackSnapshot(ids_a[seen].copy(), pa[seen], ca[seen]),
                                 TrackSnapshot(ids_b[seen_b].copy(), pb[seen_b], cb[seen_b]), reference=(R, t)))
    return statuses, (R, t), (R2, t2)


@pytest.mark.parametrize("turn_deg", [5.0, 10.0])
def test_a_turn_whose_tracks_all_get_new_ids_is_noticed_and_the_new_pose_found(turn_deg: float) -> None:
    turn = 60
    st, _, (R2, t2) = realistic_run(7, 130, turn, turn_deg)
    first_ok = next(k for k, s in enumerate(st) if s.state == "ok")
    assert first_ok < turn and all(s.state == "ok" for s in st[first_ok:turn])
    changed = next((k for k in range(turn, len(st)) if st[k].state == "changed"), None)
    assert changed is not None and st[changed].changed_now, [s.detail for s in st[turn:turn + 30:5]]
    assert changed - turn <= 25  # within 10 s: the new tracks' own pose must first be confident
    back = next(k for k in range(changed, len(st)) if st[k].accepted_now)
    pose = st[back].pose
    assert pose is not None and pose.covariance is not None
    e = error_vector(pose, R2, t2)
    assert float(e @ np.linalg.solve(pose.covariance, e)) <= chi2.ppf(0.999, 6)  # the new pose, not the old
    assert st[-1].state == "ok" and st[-1].reference_agrees is False


def test_no_false_alarm_with_frequent_id_changes_and_people_leaving() -> None:
    alarms, tested = 0, 0
    for seed in (3, 4):
        st, _, _ = realistic_run(seed, 300, None, 0.0, churn_every=6)
        first_ok = next(k for k, s in enumerate(st) if s.state == "ok")
        alarms += sum(s.changed_now for s in st)
        tested += sum(s.state == "ok" for s in st[first_ok:])
        assert all(s.state == "ok" for s in st[first_ok:]), next(s.detail for s in st[first_ok:] if s.state != "ok")
        # every walker has changed ids several times: the test stays populated with the new ids
        assert st[-1].pose is not None and len(st[-1].pose.pairs) >= 3
        assert sum(math.isfinite(s.statistic) for s in st[first_ok:]) >= 0.8 * (len(st) - first_ok)
    assert alarms == 0 and tested > 400  # false_alarm_rate 1e-4 per tick: P(any in ~500 ticks) ~ 0.05


def test_the_accumulating_test_notices_a_small_turn_of_a_near_crowd() -> None:
    # B 2.5 m from the crowd's centre, 0.14 m noise per axis: a 5-degree turn shifts the walkers by ~0.2 m,
    # within one tick's noise; B keeps its track ids (its tracker's gate holds them across the small jump)
    rng = np.random.default_rng(41)
    T, n, turn = 160, 9, 70
    R = pan(90)
    t = np.array([0.0, 0.6, 2.5]) - R @ np.array([0.0, 0.6, 7.0])
    R2, t2 = pan(5.0) @ R, pan(5.0) @ t
    W = crowd(rng, n, T)
    cov = np.tile(0.14**2 * np.eye(3), (n, 1, 1))
    mon, st = PoseMonitor(), []
    for k in range(T):
        Rk, tk = (R2, t2) if k >= turn else (R, t)
        pa = W[k] + rng.normal(0, 0.14, (n, 3))
        pb = W[k] @ Rk.T + tk + rng.normal(0, 0.14, (n, 3))
        st.append(mon.step(k, TrackSnapshot(np.arange(n), pa, cov), TrackSnapshot(np.arange(n) + 20, pb, cov)))
    first_ok = next(k for k, s in enumerate(st) if s.state == "ok")
    assert first_ok < turn and all(s.state == "ok" for s in st[first_ok:turn])
    changed = next((k for k in range(turn, T) if st[k].changed_now), None)
    assert changed is not None and changed - turn <= 25, [s.detail for s in st[turn::10]]
