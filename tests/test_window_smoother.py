"""The constant-velocity Kalman smoother of the observed window (ego/window_smoother.py) and its use in fusion."""

import numpy as np
import pytest

from ego.bench.smoother_reference import smooth_states_stacked
from ego.fusion import Observation, TrackFusion, combined_measurements
from ego.window_smoother import INITIAL_SPEED_STD, propagated_state_cov, smooth_states, smooth_states_and_cov
from shared.timegrid import STEP_S


def map_states(z: np.ndarray, R: np.ndarray, present: np.ndarray, accel_std: float) -> np.ndarray:
    return map_solution(z, R, present, accel_std)[0]


def map_solution(z: np.ndarray, R: np.ndarray, present: np.ndarray, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """The same model solved as one least-squares problem (an independent check of filter + RTS): unknowns the
    state at the first sample and the accelerations w_k (2,) held over each step; cost the velocity prior at
    the first sample, sum |w_k|^2 / a^2 and the measurements' Mahalanobis terms. z (T, 2), R (T, 2, 2)."""
    j0 = int(np.flatnonzero(present)[0])
    T = len(z)
    n = 4 + 2 * (T - 1 - j0)
    dt = STEP_S
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    G = np.zeros((4, 2))
    G[0, 0] = G[1, 1] = dt**2 / 2
    G[2, 0] = G[3, 1] = dt
    # x_j = A_j u, u = [x_j0, w_j0, ..., w_{T-2}]
    A = [np.zeros((4, n)) for _ in range(T)]
    A[j0][:, :4] = np.eye(4)
    for j in range(j0, T - 1):
        A[j + 1] = F @ A[j]
        c = 4 + 2 * (j - j0)
        A[j + 1][:, c:c + 2] += G
    rows, rhs = [], []
    for i in (2, 3):  # velocity prior N(0, s^2)
        rows.append(A[j0][i] / INITIAL_SPEED_STD)
        rhs.append(0.0)
    for c in range(4, n):
        e = np.zeros(n)
        e[c] = 1.0 / accel_std
        rows.append(e)
        rhs.append(0.0)
    for j in range(j0, T):
        if present[j]:
            W = np.linalg.cholesky(np.linalg.inv(R[j])).T  # W^T W = R^-1
            rows.extend(W @ A[j][:2])
            rhs.extend(W @ z[j])
    J = np.array(rows)
    u = np.linalg.lstsq(J, np.array(rhs), rcond=None)[0]
    out = np.full((T, 4), np.nan)
    for j in range(j0, T):
        out[j] = A[j] @ u
    # the posterior covariance of the unknowns is (J^T J)^-1 (every row is whitened): the last state's follows
    return out, A[T - 1] @ np.linalg.inv(J.T @ J) @ A[T - 1].T


def test_smoother_is_the_least_squares_solution_of_its_model() -> None:
    rng = np.random.default_rng(3)
    T = 12
    z = np.cumsum(rng.normal(0.4, 0.1, (2, T, 2)), axis=1)
    R = np.stack([np.diag([0.09**2, 0.03**2]), np.array([[0.02, 0.005], [0.005, 0.01]])])[:, None].repeat(T, 1)
    present = np.ones((2, T), bool)
    present[0, [0, 1, 5, 6]] = False  # starts late, a hole of two ticks
    present[1, 9] = False
    got = smooth_states(z, R, present, 0.4)
    for i in range(2):
        np.testing.assert_allclose(got[i], map_states(z[i], R[i], present[i], 0.4), atol=1e-9, equal_nan=True)
    assert np.isnan(got[0, :2]).all() and np.isfinite(got[0, 2:]).all()
    np.testing.assert_array_equal(smooth_states(z, R, present, 0.4, last=5), got[:, -5:])  # the window's part only


def test_the_last_state_covariance_is_the_least_squares_posterior() -> None:
    rng = np.random.default_rng(5)
    z, R, present = random_windows(rng, 6, 14, 0.2)
    states, cov = smooth_states_and_cov(z, R, present, 0.3, last=8)
    np.testing.assert_array_equal(states, smooth_states(z, R, present, 0.3, last=8))
    assert cov.shape == (6, 4, 4)
    for i in range(6):
        np.testing.assert_allclose(cov[i], map_solution(z[i], R[i], present[i], 0.3)[1], atol=1e-9)


def test_propagated_state_cov_adds_the_velocity_s_uncertainty_and_is_never_indefinite() -> None:
    rng = np.random.default_rng(8)
    z, R, present = random_windows(rng, 50, 10, 0.1)
    _, P = smooth_states_and_cov(z, R, present, 0.3)
    k = (np.arange(1, 13) * STEP_S)[:, None, None]
    anchor = P[:, 0:2, 0:2] + 0.01 * np.eye(2)  # at least the state's position covariance: exact formula
    got = propagated_state_cov(P, anchor)
    for i in range(50):
        expected = anchor[i] + k * (P[i, 0:2, 2:4] + P[i, 2:4, 0:2]) + k * k * P[i, 2:4, 2:4]
        np.testing.assert_allclose(got[i], expected, atol=1e-12)
    # an anchor below the state's own position covariance (or none) adds nothing below it: A_k P A_k^T
    low = propagated_state_cov(P, np.zeros((50, 2, 2)))
    Ak = np.concatenate([np.broadcast_to(np.eye(2), (12, 2, 2)), k * np.eye(2)], axis=2)  # (12, 2, 4)
    np.testing.assert_allclose(low, np.einsum("kab,pbc,kdc->pkad", Ak, P, Ak), atol=1e-12)
    assert np.linalg.eigvalsh(low).min() > 0 and np.linalg.eigvalsh(got).min() > 0


def random_windows(rng: np.random.Generator, n: int, T: int, absent: float) -> tuple[np.ndarray, ...]:
    """n walks of T ticks (z (n, T, 2)) with correlated covariances R (n, T, 2, 2), each tick absent with
    probability `absent` but the last."""
    z = np.cumsum(rng.normal(0.3, 0.2, (n, T, 2)), axis=1)
    L = rng.normal(0, 0.1, (n, T, 2, 2))
    R = L @ L.transpose(0, 1, 3, 2) + 0.003 * np.eye(2)
    present = rng.random((n, T)) > absent
    present[:, -1] = True
    return z, R, present


def test_every_row_of_a_large_batch_is_its_own_least_squares_solution() -> None:
    # the rows are smoothed together, element by element: each must still be the solution of its own problem,
    # with its own start, holes and correlated covariances
    rng = np.random.default_rng(8)
    n = 400
    z, R, present = random_windows(rng, n, 14, 0.25)
    got = smooth_states(z, R, present, 0.3)
    for i in rng.choice(n, 25, replace=False):
        np.testing.assert_allclose(got[i], map_states(z[i], R[i], present[i], 0.3), atol=1e-8, equal_nan=True)


def test_the_element_wise_smoother_gives_the_stacked_matrix_reference_s_states() -> None:
    z, R, present = random_windows(np.random.default_rng(11), 300, 14, 0.3)
    for last in (None, 8):
        got, ref = smooth_states(z, R, present, 0.25, last=last), smooth_states_stacked(z, R, present, 0.25, last=last)
        assert np.array_equal(np.isnan(got), np.isnan(ref))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-11, equal_nan=True)


def test_kalman_velocity_is_closer_to_the_truth_than_backward_differences() -> None:
    # tracked positions as the demo's agents publish them: about 0.09 m of noise in depth and 0.03 m across, and
    # walkers whose heading turns slowly; the velocity of the window's last tick (where a forecast starts)
    rng = np.random.default_rng(0)
    n, T = 400, 14
    t = np.arange(T) * STEP_S
    speed = rng.uniform(0.6, 1.6, n)
    heading = rng.uniform(0, 2 * np.pi, n)[:, None] + rng.uniform(-0.15, 0.15, n)[:, None] * t  # rad
    vel = speed[:, None, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    pos = np.cumsum(vel * STEP_S, axis=1)
    R = np.diag([0.09**2, 0.03**2])
    z = pos + rng.multivariate_normal([0, 0], R, (n, T))
    true_v = (pos[:, -1] - pos[:, -2]) / STEP_S
    backward = (z[:, -1] - z[:, -2]) / STEP_S
    smoothed = smooth_states(z, np.broadcast_to(R, (n, T, 2, 2)), np.ones((n, T), bool), 0.25)[:, -1, 2:]
    err_b = np.sqrt(np.mean(np.sum((backward - true_v) ** 2, axis=1)))
    err_k = np.sqrt(np.mean(np.sum((smoothed - true_v) ** 2, axis=1)))
    assert err_k < 0.5 * err_b, (err_k, err_b)


def test_bad_shapes_and_accel_std_are_refused() -> None:
    with pytest.raises(ValueError, match="pos"):
        smooth_states(np.zeros((1, 3, 3)), np.zeros((1, 3, 2, 2)), np.ones((1, 3), bool), 0.25)
    with pytest.raises(ValueError, match="accel_std"):
        smooth_states(np.zeros((1, 3, 2)), np.zeros((1, 3, 2, 2)), np.ones((1, 3), bool), 0.0)


def _obs(k: int, rng: np.random.Generator) -> Observation:
    return Observation("ego", 1, np.array([0.5 * k, 0.1 * k]) + rng.normal(0, 0.08, 2), np.zeros(2),
                       0.08**2 * np.eye(2), True)


def test_fusion_window_is_the_smoother_over_the_past_only() -> None:
    rng = np.random.default_rng(1)
    seq = [_obs(k, rng) for k in range(20)]
    f = TrackFusion("ego", gate_m=2.0, max_age_ticks=5)
    for k in range(12):
        if k != 9:  # a one-tick hole inside the window
            f.step(k, [seq[k]])
        else:
            f.step(k, [])
    plain = f.due(11, 8)
    (tr, win), = f.due(11, 8, accel_std=0.25)
    assert [t.gid for t, _ in plain] == [tr.gid]  # the same windows are due
    ticks = [k for k in range(12) if k != 9]
    z = np.zeros((1, 12, 2))
    z[0, ticks] = [seq[k].position for k in ticks]
    present = np.zeros((1, 12), bool)
    present[0, ticks] = True
    expect = smooth_states(z, np.broadcast_to(0.08**2 * np.eye(2), (1, 12, 2, 2)), present, 0.25)[0, -8:]
    np.testing.assert_allclose(win, expect, atol=1e-12)
    # later samples would change the estimate of tick 11 (smoothing), but the window at 11 never sees them
    for k in range(12, 15):
        f.step(k, [seq[k]])
    later = f.due(14, 8, accel_std=0.25)[0][1]
    assert np.abs(later[-4] - win[-1]).max() > 1e-6


def test_a_tick_measures_a_track_by_all_cameras_that_see_it() -> None:
    # track 0: two cameras see it, one precise across x and one across y, and a third only coasts; track 1: only
    # coasting observations, the best-ranked of which is its measurement
    pos = np.array([[1.0, 0.0], [0.0, 1.0], [5.0, 5.0], [9.0, 9.0], [8.0, 8.0]])
    cov = np.array([np.diag([0.01, 1.0]), np.diag([1.0, 0.01]), 0.001 * np.eye(2), np.eye(2), 2 * np.eye(2)])
    visible = np.array([True, True, False, False, False])
    track_of = np.array([0, 0, 0, 1, 1])
    z, zc = combined_measurements(pos, cov, visible, track_of, np.array([0, 4]), 2)
    info = np.linalg.inv(cov[0]) + np.linalg.inv(cov[1])
    np.testing.assert_allclose(zc[0], np.linalg.inv(info))
    np.testing.assert_allclose(z[0], np.linalg.solve(info, np.linalg.inv(cov[0]) @ pos[0] + np.linalg.inv(cov[1]) @ pos[1]))
    assert abs(z[0, 0] - 1.0) < 0.02 and abs(z[0, 1] - 1.0) < 0.02  # each camera's precise axis wins
    np.testing.assert_allclose(z[1], pos[4])
    np.testing.assert_allclose(zc[1], cov[4])


def test_fusion_window_measures_with_both_cameras_where_both_see() -> None:
    rng = np.random.default_rng(2)
    f = TrackFusion("ego", gate_m=2.0, max_age_ticks=5)
    truth = [np.array([0.5 * k, 0.0]) for k in range(10)]
    ego_cov, other_cov = np.diag([0.2**2, 0.02**2]), np.diag([0.02**2, 0.2**2])
    for k, p in enumerate(truth):
        f.step(k, [Observation("ego", 1, p + rng.multivariate_normal([0, 0], ego_cov), np.zeros(2), ego_cov, True),
                   Observation("cam1", 4, p + rng.multivariate_normal([0, 0], other_cov), np.zeros(2), other_cov, True)])
    (tr, win), = f.due(9, 8, accel_std=0.25)
    assert tr.history[9].agent == "ego"  # the fused sample is still the ego's own
    (_, plain), = f.due(9, 8)
    err_both = np.abs(win[:, :2] - np.array(truth[2:])).max()
    err_ego = np.abs(plain[:, :2] - np.array(truth[2:])).max()
    assert err_both < 0.1 < err_ego, (err_both, err_ego)


def turning_walkers(rng: np.random.Generator, n: int, T: int, turn_at: int, noise: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """n walkers at 1.2 m/s that turn by 90 degrees (left or right) at tick `turn_at`, as the demo's loops do;
    (noisy positions (n, T, 2), true velocity of the last tick (n, 2))."""
    heading = rng.uniform(0, 2 * np.pi, n)[:, None] + np.where(np.arange(T) >= turn_at, 1.0, 0.0) * \
        rng.choice([-np.pi / 2, np.pi / 2], n)[:, None]
    vel = 1.2 * np.stack([np.cos(heading), np.sin(heading)], -1)
    pos = np.cumsum(vel * STEP_S, axis=1)
    return pos + rng.multivariate_normal([0, 0], noise, (n, T)), vel[:, -1]


def velocity_rms(z: np.ndarray, noise: np.ndarray, true_v: np.ndarray, accel: float, maneuver: float | None) -> float:
    n, T = z.shape[:2]
    v = smooth_states(z, np.broadcast_to(noise, (n, T, 2, 2)), np.ones((n, T), bool), accel,
                      maneuver_accel_std=maneuver)[:, -1, 2:]
    return float(np.sqrt(np.mean(np.sum((v - true_v) ** 2, axis=1))))


def test_manoeuvre_noise_follows_a_turn_the_low_noise_filter_lags() -> None:
    # 3 ticks (1.2 s) after a 90-degree turn, the shipped low noise without manoeuvres still points the
    # velocity far from the new heading; with the manoeuvre step (two steps beyond the gate) it has mostly turned
    rng = np.random.default_rng(4)
    noise = np.diag([0.09**2, 0.03**2])
    z, true_v = turning_walkers(rng, 400, 16, 13, noise)
    lagging = velocity_rms(z, noise, true_v, 0.1, None)
    following = velocity_rms(z, noise, true_v, 0.1, 0.4)
    print(f"\nvelocity RMS error 1.2 s after a 90 deg turn: {lagging:.3f} m/s without manoeuvres, {following:.3f} with")
    assert following < 0.75 * lagging, (following, lagging)


def test_manoeuvre_noise_keeps_a_straight_walk_as_smooth_as_without() -> None:
    # on straight walks the gate is rarely crossed twice in a row by chance: the velocity is as good as the
    # plain low-noise filter's, and much better than the earlier default's 0.25 m/s^2
    rng = np.random.default_rng(5)
    noise = np.diag([0.09**2, 0.03**2])
    z, true_v = turning_walkers(rng, 400, 16, 99, noise)
    plain, switching, earlier = (velocity_rms(z, noise, true_v, a, m) for a, m in ((0.1, None), (0.1, 0.4), (0.25, None)))
    print(f"\nvelocity RMS error on straight walks: {plain:.3f} m/s plain, {switching:.3f} switching, {earlier:.3f} at 0.25")
    assert switching < 1.1 * plain and switching < 0.8 * earlier, (plain, switching, earlier)


def test_manoeuvre_noise_changes_nothing_where_no_step_crosses_the_gate() -> None:
    # noise-free straight walks: no innovation beyond the gate, so the states are the plain smoother's exactly;
    # and a manoeuvre noise equal to accel_std is the plain model whatever crosses the gate
    z = np.cumsum(np.full((3, 12, 2), 0.45), axis=1)
    R = np.broadcast_to(np.eye(2) * 0.05**2, (3, 12, 2, 2))
    present = np.ones((3, 12), bool)
    plain = smooth_states(z, R, present, 0.1)
    np.testing.assert_array_equal(smooth_states(z, R, present, 0.1, maneuver_accel_std=0.4), plain)
    zn, Rn, pn = random_windows(np.random.default_rng(2), 50, 14, 0.2)
    np.testing.assert_allclose(smooth_states(zn, Rn, pn, 0.3, maneuver_accel_std=0.3), smooth_states(zn, Rn, pn, 0.3),
                               rtol=0, atol=1e-12, equal_nan=True)
    with pytest.raises(ValueError, match="maneuver_accel_std"):
        smooth_states(z, R, present, 0.1, maneuver_accel_std=0.0)


def test_one_step_beyond_the_gate_is_an_outlier_not_a_manoeuvre() -> None:
    # a straight walk with one position 0.26 m (about 5 sigma) off, a detection glitch: only its own step
    # crosses the gate. Were one step enough for a manoeuvre, the outlier would get the large noise and swing
    # the last velocity (by 0.024 m/s here, 0.12 m at +4.8 s); with two it does not: the plain filter's states.
    # (A far larger outlier pulls the filter so much that the next step crosses too; that one is taken for a
    # manoeuvre either way.)
    z = np.cumsum(np.full((1, 14, 2), [0.48, 0.0]), axis=1)
    z[0, 10, 1] += 0.26
    R = np.broadcast_to(np.eye(2) * 0.05**2, (1, 14, 2, 2))
    present = np.ones((1, 14), bool)
    plain = smooth_states(z, R, present, 0.1)
    np.testing.assert_array_equal(smooth_states(z, R, present, 0.1, maneuver_accel_std=0.4), plain)
    single = smooth_states(z, R, present, 0.1, maneuver_accel_std=0.4, maneuver_steps=1)
    assert abs(single[0, -1, 3] - plain[0, -1, 3]) > 0.02
