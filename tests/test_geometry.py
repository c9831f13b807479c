import numpy as np
import pytest

from shared import geometry as g


def random_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return g.euler_to_matrix(rng.uniform(-60, 60, 3)), rng.uniform(-5, 5, 3)


def test_euler_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        rpy = rng.uniform([-179, -89, -179], [179, 89, 179])
        R = g.euler_to_matrix(rpy)
        assert g.is_rotation(R)
        np.testing.assert_allclose(g.matrix_to_euler(R), rpy, atol=1e-8)


def test_yaw_rotates_about_z() -> None:
    R = g.euler_to_matrix([0, 0, 90])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_transform_round_trip_and_paper_equation() -> None:
    rng = np.random.default_rng(1)
    R, t = random_pose(rng)
    X_ref = rng.normal(size=(20, 3))
    X_other = X_ref @ R.T + t  # X_other = R X_ref + t
    np.testing.assert_allclose(g.into_reference(R, t, X_other), X_ref, atol=1e-12)
    T = g.se3(R, t)
    np.testing.assert_allclose(g.apply(g.se3_inverse(T), g.apply(T, X_ref)), X_ref, atol=1e-12)


def test_velocity_transform_ignores_translation() -> None:
    rng = np.random.default_rng(2)
    R, t = random_pose(rng)
    p0, v_ref = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    # a point moving with v_ref in the reference frame, seen from the other camera
    a, b = p0 @ R.T + t, (p0 + v_ref) @ R.T + t
    v_other = b - a
    np.testing.assert_allclose(g.rotate_vectors_into_reference(R, v_other), v_ref, atol=1e-12)
    np.testing.assert_allclose(g.rotate_vectors_into_reference(R, v_other), g.into_reference(R, t, b) - g.into_reference(R, t, a), atol=1e-12)


def test_covariance_transform_matches_samples() -> None:
    rng = np.random.default_rng(3)
    R, t = random_pose(rng)
    A = rng.normal(size=(3, 3))
    S_other = A @ A.T + 0.1 * np.eye(3)
    samples = rng.multivariate_normal(np.zeros(3), S_other, size=200_000)
    S_ref_empirical = np.cov(g.into_reference(R, t, samples).T)
    S_ref = g.rotate_covariances_into_reference(R, S_other[None])[0]
    np.testing.assert_allclose(S_ref, S_ref_empirical, atol=0.03 * np.abs(S_other).max())


def test_rotation_angle() -> None:
    assert g.rotation_angle_deg(np.eye(3), g.euler_to_matrix([0, 0, 30])) == pytest.approx(30.0)


def test_ground_projection_of_tilted_camera() -> None:
    # A camera pitched down 30 degrees sees a point on its optical axis 2 m ahead: 2 cos 30 forward on the ground.
    p = np.array([[0.0, 0.0, 2.0]])
    np.testing.assert_allclose(g.camera_to_ground(p, 30.0), [[0.0, 2 * np.cos(np.radians(30))]], atol=1e-12)
    np.testing.assert_allclose(g.camera_to_ground(p, 0.0), [[0.0, 2.0]], atol=1e-12)


def test_gaussian_kl_and_entropy() -> None:
    mu = np.array([0.0, 0.0])
    S = np.diag([1.0, 4.0])
    assert g.gaussian_kl(mu, S, mu, S) == pytest.approx(0.0, abs=1e-12)
    # closed form for isotropic 1-D-per-axis: KL(N(0,1)||N(1,1)) = 0.5 per axis with a unit shift in one
    assert g.gaussian_kl(mu, np.eye(2), np.array([1.0, 0.0]), np.eye(2)) == pytest.approx(0.5)
    assert g.gaussian_entropy(np.eye(2)) == pytest.approx(np.log(2 * np.pi * np.e))
    # KL is not symmetric when covariances differ
    assert g.gaussian_kl(mu, S, mu, np.eye(2)) != pytest.approx(g.gaussian_kl(mu, np.eye(2), mu, S))
