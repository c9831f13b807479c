import numpy as np

from ego.config import FusionConfig
from ego.fusion import Observation, TrackFusion, consistency_chi2, observations_from_batch
from shared.geometry import euler_to_matrix
from shared.wire import Header, Track, TrackBatch


def obs(agent: str, lid: int, x: float, y: float, visible: bool = True) -> Observation:
    return Observation(agent, lid, np.array([x, y]), np.array([1.0, 0.0]), 0.01 * np.eye(2), visible)


def test_same_pedestrian_from_two_cameras_is_one_track_preferring_the_ego() -> None:
    f = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(10):
        f.step(k, [obs("ego", 1, 0.4 * k, 0.0), obs("cam1", 7, 0.4 * k + 0.2, 0.1)])
    assert len(f.tracks) == 1
    tr = next(iter(f.tracks.values()))
    assert tr.history[9].agent == "ego" and tr.history[9].sources == ("cam1", "ego") and tr.history[9].ego_sees


def test_hidden_from_ego_is_filled_from_other_camera_and_ego_takes_over_again() -> None:
    f = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(20):
        o = [obs("cam1", 3, 0.4 * k + 0.1, 0.0)]
        if not 8 <= k < 14:  # hidden from the ego between ticks 8 and 13
            o.append(obs("ego", 1 if k < 8 else 2, 0.4 * k, 0.0))  # a new local id after the occlusion
        f.step(k, o)
    assert len(f.tracks) == 1
    tr = next(iter(f.tracks.values()))
    assert [tr.history[k].agent for k in (7, 8, 13, 14)] == ["ego", "cam1", "cam1", "ego"]
    assert not tr.history[10].ego_sees and tr.history[14].ego_sees
    due = f.due(19, 8)
    assert len(due) == 1 and due[0][1].shape == (8, 4)
    np.testing.assert_allclose(due[0][1][-1, 2:], [1.0, 0.0], atol=1e-9)  # backward-difference velocity


def test_a_walker_only_another_camera_sees_is_not_merged_into_the_ego_track_beside_them() -> None:
    # A walks at y = 0, seen by the ego; B walks beside A at y = 0.7 m, seen only by cam1 (hidden from the
    # ego); both sightings 0.1 m sigma. Within the 1 m gate, B's new track used to join A's: the shipped
    # consistency test (0.7^2 / 0.02 = 24.5 > 18.4) keeps B apart, while cam1's sighting of A itself, 0.2 m
    # off, still joins A's track
    def run(chi2: float, b_y: float) -> TrackFusion:
        f = TrackFusion("ego", gate_m=1.0, max_age_ticks=5, consistency_chi2=chi2)
        for k in range(10):
            f.step(k, [obs("ego", 1, 0.4 * k, 0.0), obs("cam1", 7, 0.4 * k + 0.1, b_y)])
        return f

    shipped = consistency_chi2(FusionConfig().consistency_probability)
    assert shipped == consistency_chi2(0.9999) and abs(shipped - 18.4207) < 1e-4
    assert len(run(shipped, 0.7).tracks) == 2  # A and B
    assert len(run(consistency_chi2(1.0), 0.7).tracks) == 1  # the gate alone: B merged into A's track
    one = run(shipped, 0.2)
    assert len(one.tracks) == 1 and next(iter(one.tracks.values())).history[9].sources == ("cam1", "ego")


def test_gate_separates_people() -> None:
    f = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(5):
        f.step(k, [obs("ego", 1, 0.4 * k, 0.0), obs("cam1", 1, 0.4 * k, 3.0)])
    assert len(f.tracks) == 2


def test_stale_tracks_expire() -> None:
    f = TrackFusion("ego", gate_m=1.0, max_age_ticks=3)
    for k in range(9):
        f.step(k, [obs("cam1", 1, 0.4 * k, 0.0)])
    assert f.due(10, 8)[0][0].last_tick == 8  # 2 ticks old: still forecast, from its last 8 samples
    for k in range(9, 14):
        f.step(k, [])
    assert f.tracks == {} and f.due(14, 8) == []


def test_batch_transform_into_ego_ground() -> None:
    # cam1 is the ego camera turned 90 degrees about its y axis (down) and shifted: check a known point
    R = euler_to_matrix([0.0, 90.0, 0.0])
    t = np.array([0.5, 0.0, 1.0])
    X_ego = np.array([2.0, 0.3, 4.0])
    X_cam1 = R @ X_ego + t
    b = TrackBatch(Header("cam1", 0, 1, 1.0), [Track(1, X_cam1, R @ np.array([1.0, 0, 0]), 0.01 * np.eye(3), True)])
    (o,) = observations_from_batch(b, R, t)
    np.testing.assert_allclose(o.position, [2.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(o.velocity, [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(o.cov, 0.01 * np.eye(2), atol=1e-12)


def test_a_missing_tick_is_interpolated_not_a_reason_to_stop_forecasting() -> None:
    f = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(12):
        if k in (8, 9):  # two ticks lost (late batches, or ticks the ego skipped)
            f.step(k, [])
            continue
        f.step(k, [obs("ego", 1, 0.4 * k, 0.0)])
    (tr, arr), = f.due(11, 8)
    np.testing.assert_allclose(arr[:, 0], 0.4 * np.arange(4, 12), atol=1e-12)
    np.testing.assert_allclose(arr[1:, 2], 1.0, atol=1e-9)
    f2 = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(12):
        f2.step(k, [] if k in (6, 7, 8) else [obs("ego", 1, 0.4 * k, 0.0)])
    assert f2.due(11, 8) == []  # a hole of 3 ticks is too long to fill
    f3 = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(12):
        f3.step(k, [] if k == 4 else [obs("ego", 1, 0.4 * k, 0.0)])
    (tr, arr), = f3.due(11, 8)  # the hole is the window's first tick: filled from tick 3
    np.testing.assert_allclose(arr[:, 0], 0.4 * np.arange(4, 12), atol=1e-12)
    np.testing.assert_allclose(arr[:, 2], 1.0, atol=1e-9)


def test_velocity_is_not_differenced_across_a_switch_of_cameras() -> None:
    """cam1 sees the pedestrian 0.3 m off from where the ego does: switching source must not add 0.75 m/s."""
    f = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(6):
        o = [obs("cam1", 3, 0.4 * k + 0.3, 0.0)]
        if k < 3:
            o.append(obs("ego", 1, 0.4 * k, 0.0))
        f.step(k, o)
    tr = next(iter(f.tracks.values()))
    assert tr.history[2].agent == "ego" and tr.history[3].agent == "cam1"
    np.testing.assert_allclose(tr.history[3].velocity, [1.0, 0.0])  # kept across the switch, not (0.3 + 0.4) / 0.4
    np.testing.assert_allclose(tr.history[4].velocity, [1.0, 0.0])


def test_a_link_is_broken_when_its_camera_strays_from_the_ego_s_observation() -> None:
    # cam1's track 5 follows the ego's pedestrian A, then (its tracker swapped people) follows B 5 m away,
    # whom the ego cannot see: B must become a track of its own, not vanish inside A's
    f = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(5):
        f.step(k, [obs("ego", 1, 0.4 * k, 0.0), obs("cam1", 5, 0.4 * k, 0.2)])
    assert len(f.tracks) == 1
    (a,) = f.tracks
    for k in range(5, 9):
        f.step(k, [obs("ego", 1, 0.4 * k, 0.0), obs("cam1", 5, 0.4 * k, 5.0)])
    assert len(f.tracks) == 2
    b = next(g for g in f.tracks if g != a)
    assert f.tracks[a].history[8].sources == ("ego",) and f.tracks[a].history[8].position[1] == 0.0
    assert f.tracks[b].history[8].sources == ("cam1",) and f.tracks[b].history[8].position[1] == 5.0
    assert f.links[("cam1", 5)][0] == b


def test_a_coasting_observation_that_drifts_does_not_break_a_link() -> None:
    # the ego loses A behind a wall and its tracker coasts on, drifting away; cam1 still sees A: cam1's
    # observation stays on A's track, whose history (and so its forecast) goes on
    f = TrackFusion("ego", gate_m=1.0, max_age_ticks=5)
    for k in range(5):
        f.step(k, [obs("ego", 1, 0.4 * k, 0.0), obs("cam1", 5, 0.4 * k, 0.2)])
    for k in range(5, 9):
        f.step(k, [obs("ego", 1, 0.4 * k, 0.5 * (k - 4), visible=False), obs("cam1", 5, 0.4 * k, 0.2)])
    assert len(f.tracks) == 1
    tr = next(iter(f.tracks.values()))
    assert tr.history[8].agent == "cam1" and len(f.due(8, 8)) == 1


def test_a_camera_back_after_a_short_pause_keeps_its_pedestrians_global_ids() -> None:
    """cam1 alone sees two people (local ids 7 and 8); it pauses for 10 ticks (its tracks expire after
    max_age_ticks 5) and comes back with the same local ids, and a third person (9): 7 and 8 get their global
    ids back (links outlive their tracks by relink_ticks), 9 a new one; the reference implementation agrees.
    After a pause longer than relink_ticks, they are new tracks."""
    from ego.bench.fusion_reference import TrackFusion as ReferenceFusion

    for impl in (TrackFusion, ReferenceFusion):
        f = impl("ego", gate_m=1.0, max_age_ticks=5, relink_ticks=25)
        for k in range(10):
            f.step(k, [obs("cam1", 7, 0.4 * k, 0.0), obs("cam1", 8, 0.4 * k, 3.0), obs("ego", 1, 0.0, -5.0)])
        before = {lid: f.links[("cam1", lid)][0] for lid in (7, 8)}
        for k in range(10, 20):
            f.step(k, [obs("ego", 1, 0.0, -5.0)])
        assert ("cam1", 7) in f.links and before[7] not in f.tracks  # expired, its link kept
        f.step(20, [obs("cam1", 7, 8.0, 0.0), obs("cam1", 8, 8.0, 3.0), obs("cam1", 9, 8.0, 6.0),
                    obs("ego", 1, 0.0, -5.0)])
        after = {lid: f.links[("cam1", lid)][0] for lid in (7, 8, 9)}
        assert after[7] == before[7] and after[8] == before[8], impl
        assert after[9] not in before.values() and len(f.tracks) == 4
        assert f.tracks[before[7]].history[20].position.tolist() == [8.0, 0.0] and len(f.tracks[before[7]].history) == 1
        for k in range(21, 50):  # a pause longer than relink_ticks: new tracks
            f.step(k, [obs("ego", 1, 0.0, -5.0)])
        f.step(50, [obs("cam1", 7, 8.0, 0.0)])
        assert f.links[("cam1", 7)][0] not in (*before.values(), after[9])


def test_a_tick_of_many_batches_is_mapped_as_each_camera_maps_its_own() -> None:
    # observations_from_batches maps every batch of a tick at once: each camera's track must land where the
    # definitions put it (X_ego = R^T (X_C - t), v_ego = R^T v_C, S_ego = R^T S_C R, then the pitched ego's
    # ground plane, plus the pose's own uncertainty), whatever the other cameras in the same call are
    from ego.fusion import PlacedBatch, observations_from_batches
    from shared.geometry import level_from_camera

    rng = np.random.default_rng(3)
    placed, expected = [], []
    pitch = 12.0
    L = level_from_camera(pitch)[[0, 2]]
    for c in range(7):
        R = euler_to_matrix(rng.uniform(-180, 180, 3))
        t = rng.normal(0, 4, 3)
        rot_std, trans_std = [(0.0, 0.0), (0.4, 0.03)][c % 2]
        tracks = []
        for j in range(int(rng.integers(0, 5))):  # some cameras see nobody
            a = rng.normal(0, 0.2, (3, 3))
            cov = None if j == 1 else a @ a.T
            tracks.append(Track(10 * c + j, rng.normal(0, 5, 3), rng.normal(0, 1, 3), cov, bool(j % 3)))
            S = 0.3**2 * np.eye(3) if cov is None else cov
            p = L @ (R.T @ (tracks[-1].p - t))
            extra = trans_std**2 + (np.linalg.norm(p) * np.radians(rot_std)) ** 2
            expected.append((f"cam{c}", 10 * c + j, p, L @ (R.T @ tracks[-1].v), L @ R.T @ S @ R @ L.T + extra * np.eye(2),
                             bool(j % 3)))
        placed.append(PlacedBatch(TrackBatch(Header(f"cam{c}", 0, 1, 1.0), tracks), R, t, rot_std, trans_std))
    got = observations_from_batches(placed, pitch)
    assert len(got) == len(expected) > 8
    for o, (agent, lid, p, v, S, visible) in zip(got.rows(), expected, strict=True):
        assert (o.agent, o.local_id, o.visible) == (agent, lid, visible)
        np.testing.assert_allclose(o.position, p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(o.velocity, v, rtol=0, atol=1e-12)
        np.testing.assert_allclose(o.cov, S, rtol=0, atol=1e-12)
