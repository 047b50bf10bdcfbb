"""Every factor's Jacobians against central differences on the Pose3 manifold, per key, float64,
masked rows included; Jacobians only when asked; zero residual at the true poses."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gmac_graph.depth import DepthStack
from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.cycle import CycleMeasurement, cycle_factor, cycle_residual
from gmac_graph.factors.keypoints import KeypointMeasurement, keypoint_factor
from gmac_graph.factors.reprojection import (
    DepthPairMeasurement,
    DepthTargetMeasurement,
    depth_pair_factor,
    depth_residual,
    depth_target_factor,
)
from gmac_graph.geometry import backproject, invert, matrix_from_pose, project
from tests.manifold import check_factor_jacobians

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])


def smooth_depth_map() -> np.ndarray:
    """A smooth analytic surface (so central differences stay inside one bilinear cell) with a
    hole, so some points are masked."""
    vv, uu = np.mgrid[0:H, 0:W]
    D = 2.0 + 0.3 * np.sin(uu / 9.0) + 0.2 * np.cos(vv / 7.0)
    D[50:70, 10:40] = 0.0
    return D


@pytest.fixture(scope="module")
def level():
    # grad_sigma_px=0: the Jacobian is the exact derivative of the bilinear residual
    return DepthStack(raw=smooth_depth_map()[None].copy(), grad_sigma_px=0.0).level(0.0)


def poses(n: int, seed: int = 3) -> list[gtsam.Pose3]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(
            gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(scale=0.02, size=3)), rng.normal(scale=0.04, size=3))
        )
    return out


def sample_uv(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)], axis=1)


def test_depth_pair_jacobians(level):
    uv = sample_uv(120)
    rng = np.random.default_rng(1)
    X = backproject(K, uv, 2.0 + rng.uniform(-0.3, 0.3, 120))
    m = DepthPairMeasurement(
        X_i=X, frame=np.zeros(120, dtype=np.int64), inv_sigma=np.full(120, 80.0), K_j=K, depth_j=level
    )
    f = depth_pair_factor(0, 1, m, robust_unit(120, "none", 1.0))
    J = check_factor_jacobians(f, [0, 1], poses(2))
    # some points land in the hole: masked rows are exactly zero in residual and Jacobian
    R = [matrix_from_pose(p) for p in poses(2)]
    res = depth_residual(R[0][:3, :3], R[0][:3, 3], R[1][:3, :3], R[1][:3, 3], m, True)
    assert 0 < (~res.valid).sum() < 120
    assert np.all(res.r[~res.valid] == 0.0)
    assert np.all(J[0][~res.valid] == 0.0) and np.all(J[1][~res.valid] == 0.0)
    assert np.abs(J[0][res.valid]).sum() > 0


def test_depth_target_factor_matches_pair_factors(level):
    """The grouped factor (one per target camera) gives the pair factors' residuals, stacked."""
    rng = np.random.default_rng(2)
    parts = []
    for n in range(2):
        uv = sample_uv(60, seed=10 + n)
        X = backproject(K, uv, 2.0 + rng.uniform(-0.2, 0.2, 60))
        parts.append(
            DepthPairMeasurement(
                X_i=X, frame=np.zeros(60, dtype=np.int64), inv_sigma=np.full(60, 50.0), K_j=K, depth_j=level
            )
        )
    tm = DepthTargetMeasurement.concat(parts)
    f = depth_target_factor(2, [0, 1], tm, robust_unit(120, "none", 1.0))
    ps = poses(3, seed=5)
    check_factor_jacobians(f, [2, 0, 1], [ps[2], ps[0], ps[1]])
    v = gtsam.Values()
    for k, p in enumerate(ps):
        v.insert(k, p)
    grouped = np.asarray(f.unwhitenedError(v))
    singles = np.concatenate(
        [
            np.asarray(depth_pair_factor(n, 2, parts[n], robust_unit(60, "none", 1.0)).unwhitenedError(v))
            for n in range(2)
        ]
    )
    np.testing.assert_allclose(grouped, singles, atol=1e-12)


def test_cycle_jacobians_through_both_lookups(level):
    uv = sample_uv(100, seed=4)
    stack = DepthStack(raw=smooth_depth_map()[None].copy(), grad_sigma_px=0.0)
    s = stack.sample(np.zeros(100, dtype=np.int64), uv)
    X = backproject(K, uv, s.value)
    m = CycleMeasurement(
        uv_i=uv,
        X_i=X,
        frame=np.zeros(100, dtype=np.int64),
        K_i=K,
        K_j=K,
        K_k=K,
        depth_j=level,
        depth_k=level,
        weight=0.7,
    )
    f = cycle_factor((0, 1, 2), m, robust_unit(200, "none", 1.0))
    J = check_factor_jacobians(f, [0, 1, 2], poses(3))
    rows_valid = np.abs(J[1]).sum(axis=1) > 0
    assert 0 < rows_valid.sum() < 200  # the hole masks some points
    # the depth gradient matters: on a flat map the j-Jacobian would differ
    flat = DepthStack(raw=np.full((1, H, W), 2.0), grad_sigma_px=0.0).level(0.0)
    m_flat = CycleMeasurement(
        uv_i=uv, X_i=X, frame=m.frame, K_i=K, K_j=K, K_k=K, depth_j=flat, depth_k=flat, weight=0.7
    )
    J_flat = check_factor_jacobians(
        cycle_factor((0, 1, 2), m_flat, robust_unit(200, "none", 1.0)), [0, 1, 2], poses(3)
    )
    assert not np.allclose(J[1], J_flat[1])


def test_keypoint_jacobians():
    rng = np.random.default_rng(7)
    uv = sample_uv(50, seed=8)
    X = backproject(K, uv, rng.uniform(1.0, 3.0, 50))
    m = KeypointMeasurement(X_i=X, uv_j=uv + rng.normal(scale=2.0, size=uv.shape), K_j=K, inv_sigma_px=0.5)
    check_factor_jacobians(keypoint_factor(0, 1, m, robust_unit(100, "none", 1.0)), [0, 1], poses(2))


def test_jacobians_only_when_asked(level):
    uv = sample_uv(30)
    X = backproject(K, uv, np.full(30, 2.0))
    m = DepthPairMeasurement(
        X_i=X, frame=np.zeros(30, dtype=np.int64), inv_sigma=np.ones(30), K_j=K, depth_j=level
    )
    T = [matrix_from_pose(p) for p in poses(2)]
    no_j = depth_residual(T[0][:3, :3], T[0][:3, 3], T[1][:3, :3], T[1][:3, 3], m, False)
    with_j = depth_residual(T[0][:3, :3], T[0][:3, 3], T[1][:3, :3], T[1][:3, 3], m, True)
    assert no_j.J_i is None and no_j.J_j is None
    assert with_j.J_i is not None and with_j.J_i.shape == (30, 6)
    np.testing.assert_array_equal(no_j.r, with_j.r)
    cm = CycleMeasurement(
        uv_i=uv, X_i=X, frame=m.frame, K_i=K, K_j=K, K_k=K, depth_j=level, depth_k=level, weight=1.0
    )
    P = [(t[:3, :3], t[:3, 3]) for t in T] + [(np.eye(3), np.zeros(3))]
    assert cycle_residual((P[0], P[1], P[2]), cm, False).J is None


def test_zero_residual_at_true_poses_on_a_consistent_pair():
    """Camera j's depth rendered from camera i's plane: residuals vanish at the true relative pose
    and not at a perturbed one."""
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    d = 2.0  # plane n . X = d in the reference (= camera i) frame
    T_ref_j = np.eye(4)
    T_ref_j[:3, 3] = [0.15, 0.02, 0.0]
    vv, uu = np.mgrid[0:H, 0:W]
    rays_j = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu, dtype=float)], -1)
    o = T_ref_j[:3, 3]
    t = (d - n @ o) / (rays_j @ n)  # ray length along rays with z = 1 gives z = t
    lvl = DepthStack(raw=t[None], grad_sigma_px=0.0).level(0.0)
    uv = sample_uv(200, seed=3)
    rays_i = backproject(K, uv, np.ones(200))
    X_i = rays_i * (d / (rays_i @ n))[:, None]
    m = DepthPairMeasurement(
        X_i=X_i, frame=np.zeros(200, dtype=np.int64), inv_sigma=np.ones(200), K_j=K, depth_j=lvl
    )
    res = depth_residual(np.eye(3), np.zeros(3), T_ref_j[:3, :3], T_ref_j[:3, 3], m, False)
    assert res.valid.sum() > 150
    # bilinear interpolation of z on a slanted plane is exact to second order only
    assert np.abs(res.raw_m[res.valid]).max() < 2e-4
    moved = depth_residual(np.eye(3), np.zeros(3), T_ref_j[:3, :3], T_ref_j[:3, 3] + [0, 0, 0.01], m, False)
    assert np.median(np.abs(moved.raw_m[moved.valid])) > 5e-3
    # and the projection convention matches: p_j projects where camera j sees it
    p_j = X_i @ invert(T_ref_j)[:3, :3].T + invert(T_ref_j)[:3, 3]
    assert np.all(np.isfinite(project(K, p_j)))
