"""Local plane fits, the stream's source sampling and association, and the plane-frozen depth
factor (Jacobians against central differences; agreement with the depth-lookup factor)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.plane import PlaneMeasurement, plane_factor, plane_residual
from gmac_graph.geometry import backproject, matrix_from_pose, project
from gmac_graph.measure.planes import associate_pair, clean_surface, fit_planes, sample_sources
from gmac_graph.options import NoiseOptions
from tests.manifold import check_factor_jacobians

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])


def tilted_plane(a: float = 2.0, b: float = 0.004, c: float = -0.003) -> np.ndarray:
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    return a + b * (uu - 80) + c * (vv - 60)


def test_fit_planes_recovers_a_plane_and_marks_edges_and_holes():
    D = tilted_plane()
    D[:, 100:] += 0.3  # a depth step at u = 100
    D[9:16, 19:26] = 0.0  # a hole that covers a whole window
    D[70:76:2, 130:136:3] = 0.0  # scattered invalid pixels in the last window: it stays usable
    centre = np.array([[50, 60], [98, 60], [22, 12], [1, 60], [132, 72]])
    fit = fit_planes(D[None], np.zeros(len(centre), dtype=np.int64), centre, radius=3)
    np.testing.assert_allclose(fit.a[0], D[60, 50], atol=1e-12)
    np.testing.assert_allclose(fit.slope[0], [0.004, -0.003], atol=1e-12)
    assert fit.rms[0] < 1e-6 and fit.rms[4] < 1e-6
    assert fit.rms[1] > 0.05  # the window straddles the step
    assert list(fit.valid) == [True, True, False, False, True]  # hole; window leaves the image
    clean = clean_surface(fit, 150.0, NoiseOptions())
    assert list(clean) == [True, False, False, False, True]


def test_clean_surface_rejects_grazing_planes():
    steep = tilted_plane(b=0.2)  # 0.2 m per pixel at 2 m, 150 px focal: slope 15, grazing
    fit = fit_planes(steep[None], np.zeros(1, dtype=np.int64), np.array([[80, 60]]), radius=3)
    assert fit.valid[0] and fit.rms[0] < 1e-6
    assert not clean_surface(fit, 150.0, NoiseOptions())[0]


def test_sample_sources_lie_on_the_surface_and_spread():
    D = tilted_plane()
    D[:, :40] = 0.0  # no depth on the left quarter
    rng = np.random.default_rng(0)
    s = sample_sources(D[None], K, 200, 3, NoiseOptions(), rng)
    assert 150 <= len(s.X) <= 200
    u = s.uv[:, 0].astype(int)
    v = s.uv[:, 1].astype(int)
    assert np.all(u >= 40)  # no point inside the hole (windows may reach into it)
    np.testing.assert_allclose(s.X[:, 2], D[v, u], atol=1e-9)
    # a prefix of the points already spans the image (they come in random order)
    assert np.ptp(s.uv[:40, 1]) > 0.6 * H and np.ptp(s.uv[:40, 0]) > 0.5 * (W - 40)


def plane_depth(n: np.ndarray, d: float, origin: np.ndarray) -> np.ndarray:
    """Depth map of the 3-D plane n . X = d seen from a camera at ``origin`` (i's orientation)."""
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)
    return (d - n @ origin) / (rays @ n)


def test_associate_pair_at_the_truth_and_off_it():
    """Two views of one tilted 3-D plane: at the true relative pose every clean point agrees to
    the plane fit's precision; shifted by 5 cm along the optical axis, none does."""
    n = np.array([0.2, -0.1, 1.0])
    o = np.array([0.1, 0.0, 0.0])  # camera j 10 cm to the right of i, same orientation
    D_i = plane_depth(n, 2.0, np.zeros(3))
    D_j = plane_depth(n, 2.0, o)
    noise = NoiseOptions()
    src = sample_sources(D_i[None], K, 300, 3, noise, np.random.default_rng(1))
    T_j_i = np.eye(4)
    T_j_i[:3, 3] = -o
    args = (D_j[None], K, 3, noise, 0.10, 4.0, 3.0, 500, 10)
    good = associate_pair(src, T_j_i, *args)
    assert good.points is not None and good.candidates > 150
    assert good.inliers == good.candidates
    # depth is not linear in pixels on a 3-D plane: the fit is exact to about a tenth of a mm
    assert np.max(np.abs(good.points.raw_m)) < 2e-4
    off = T_j_i.copy()
    off[2, 3] += 0.05
    bad = associate_pair(src, off, *args)
    assert bad.candidates > 150 and bad.inliers == 0


def poses(n: int, seed: int = 3) -> list[gtsam.Pose3]:
    rng = np.random.default_rng(seed)
    return [
        gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(scale=0.02, size=3)), rng.normal(scale=0.04, size=3))
        for _ in range(n)
    ]


def plane_measurement(n: int, n_sources: int, seed: int = 0) -> PlaneMeasurement:
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(10, W - 10, n), rng.uniform(10, H - 10, n)], axis=1)
    X = backproject(K, uv, rng.uniform(1.5, 3.0, n))
    return PlaneMeasurement(
        X=X,
        source=rng.integers(0, n_sources, n),
        uv0=uv + rng.normal(scale=2.0, size=(n, 2)),
        z0=rng.uniform(1.5, 3.0, n),
        grad=rng.normal(scale=0.01, size=(n, 2)),
        inv_sigma=rng.uniform(50, 200, n),
        K_j=K,
    )


@pytest.mark.parametrize("n_sources", [1, 3])
def test_plane_factor_jacobians(n_sources):
    m = plane_measurement(80, n_sources)
    keys = list(range(n_sources + 1))
    f = plane_factor(keys[0], keys[1:], m, robust_unit(80, "none", 1.0))
    J = check_factor_jacobians(f, keys, poses(n_sources + 1))
    # rows of a source that a point does not come from are exactly zero
    for n in range(n_sources):
        assert np.all(J[n + 1][m.source != n] == 0.0)
        assert np.abs(J[n + 1][m.source == n]).sum() > 0


def test_plane_factor_rejects_a_repeated_key():
    with pytest.raises(ValueError, match="distinct"):
        plane_factor(0, [0], plane_measurement(5, 1), robust_unit(5, "none", 1.0))


def test_plane_residual_matches_the_depth_lookup_on_a_plane():
    """On a planar target depth the frozen plane is exact: the plane factor and the bilinear
    depth-lookup factor give the same residuals, at and away from the association pose."""
    rng = np.random.default_rng(4)
    uv_i = np.stack([rng.uniform(30, W - 30, 60), rng.uniform(30, H - 30, 60)], axis=1)
    X = backproject(K, uv_i, rng.uniform(1.8, 2.2, 60))
    T_i, T_j = (matrix_from_pose(p) for p in poses(2, seed=7))
    Rj, tj = T_j[:3, :3], T_j[:3, 3]
    Ri, ti = T_i[:3, :3], T_i[:3, 3]
    p_j = (X @ (Rj.T @ Ri).T) + Rj.T @ (ti - tj)
    uv0 = project(K, p_j)
    vv, uu = uv0[:, 1], uv0[:, 0]
    pm = PlaneMeasurement(
        X=X,
        source=np.zeros(60, dtype=np.int64),
        uv0=uv0,
        z0=2.0 + 0.004 * (uu - 80) - 0.003 * (vv - 60),
        grad=np.tile([0.004, -0.003], (60, 1)),
        inv_sigma=np.full(60, 100.0),
        K_j=K,
    )
    for dt in (0.0, 0.01):
        ti2 = ti + dt
        r_plane, _, _ = plane_residual([(Ri, ti2)], (Rj, tj), pm, False)
        # the depth-lookup residual on this planar map, computed directly
        q = (X @ (Rj.T @ Ri).T) + Rj.T @ (ti2 - tj)
        uq = project(K, q)
        lookup = 2.0 + 0.004 * (uq[:, 0] - 80) - 0.003 * (uq[:, 1] - 60)
        np.testing.assert_allclose(r_plane, (q[:, 2] - lookup) * 100.0, atol=1e-9)
    assert np.abs(r_plane).max() > 0.1  # the shifted pose does change the residual
