from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gmac_graph.geometry import (
    backproject,
    check_intrinsics,
    check_pose_matrix,
    invert,
    matrix_from_pose,
    perturb,
    pose_from_matrix,
    project,
    project_jacobian,
    relative,
    rotation_error_deg,
    skew,
    so3_exp,
    translation_error_mm,
)

K = np.array([[500.0, 0.0, 319.5], [0.0, 510.0, 239.5], [0.0, 0.0, 1.0]])


def random_pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = so3_exp(rng.normal(size=3))
    T[:3, 3] = rng.normal(size=3)
    return T


def test_pose_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(5):
        T = random_pose(rng)
        np.testing.assert_allclose(matrix_from_pose(pose_from_matrix(T)), T, atol=1e-12)
        np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
        P = pose_from_matrix(T)
        np.testing.assert_allclose(matrix_from_pose(P.inverse()), invert(T), atol=1e-12)


def test_relative_maps_points_of_i_into_j():
    rng = np.random.default_rng(1)
    T_ref_i, T_ref_j = random_pose(rng), random_pose(rng)
    X_i = rng.normal(size=3)
    X_ref = T_ref_i[:3, :3] @ X_i + T_ref_i[:3, 3]
    p_j = invert(T_ref_j)[:3, :3] @ X_ref + invert(T_ref_j)[:3, 3]
    T_j_i = relative(T_ref_i, T_ref_j)
    np.testing.assert_allclose(T_j_i[:3, :3] @ X_i + T_j_i[:3, 3], p_j, atol=1e-12)


def test_projection_round_trip_and_pixel_centres():
    uv = np.array([[0.0, 0.0], [319.5, 239.5], [639.0, 479.0]])
    z = np.array([1.0, 2.0, 3.5])
    X = backproject(K, uv, z)
    np.testing.assert_allclose(X[:, 2], z)
    np.testing.assert_allclose(project(K, X), uv, atol=1e-12)
    # the principal point back-projects onto the optical axis
    np.testing.assert_allclose(X[1, :2], [0.0, 0.0], atol=1e-12)


def test_projection_jacobian_numerically():
    p = np.array([[0.3, -0.2, 1.7], [-1.0, 0.5, 3.0]])
    J = project_jacobian(K, p)
    eps = 1e-6
    for d in range(3):
        dp = np.zeros(3)
        dp[d] = eps
        num = (project(K, p + dp) - project(K, p - dp)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, d], num, rtol=1e-6, atol=1e-6)


def test_skew_and_exp():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([-0.5, 0.3, 2.0])
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b))
    w = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(so3_exp(w), gtsam.Rot3.Expmap(w).matrix(), atol=1e-12)


def test_error_metrics_and_perturb():
    rng = np.random.default_rng(2)
    T = random_pose(rng)
    Tp = perturb(T, 1.1, 0.05, rng)
    assert rotation_error_deg(T, Tp) == pytest.approx(1.1, abs=1e-9)
    assert translation_error_mm(T, Tp) == pytest.approx(50.0, abs=1e-9)
    assert rotation_error_deg(T, T) == pytest.approx(0.0, abs=1e-6)


def test_checks_name_the_field():
    with pytest.raises(ValueError, match=r"cam\.K: expected a 3x3"):
        check_intrinsics(np.eye(4), "cam.K")
    with pytest.raises(ValueError, match="non-singular"):
        check_intrinsics(np.zeros((3, 3)) + np.diag([0, 0, 1.0]), "cam.K")
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match=r"priors\.c1: expected a rotation"):
        check_pose_matrix(bad, "priors.c1")
    with pytest.raises(ValueError, match="4x4"):
        check_pose_matrix(np.eye(3), "x")
