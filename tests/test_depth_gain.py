"""Depth gain and offset variables (issue 20): the gained factors' Jacobians against central
differences (poses on the manifold, gains in the plane), the gains' effect on the residual, and the
solve and the stream recovering per-camera gains on several seeds."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.depth_gain import correct_points, gain_key, gained_factor, gained_residual
from gmac_graph.factors.plane import PlaneMeasurement, plane_residual
from gmac_graph.geometry import backproject
from gmac_graph.io.scene import calibration_from_json
from gmac_graph.measure.metrics import pose_errors
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene, calibrate_stream
from gmac_graph.solve.engine import EngineOptions
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig
from tests.test_factors import K, photo_measurement, poses, sample_uv


def plane_measurement(n: int, n_sources: int, seed: int = 1) -> PlaneMeasurement:
    rng = np.random.default_rng(seed)
    uv = sample_uv(n, seed=seed + 1)
    return PlaneMeasurement(
        X=backproject(K, uv, rng.uniform(1.0, 3.0, n)),
        source=rng.integers(0, n_sources, n),
        uv0=uv + rng.normal(scale=1.0, size=(n, 2)),
        z0=rng.uniform(1.0, 3.0, n),
        grad=rng.normal(scale=0.004, size=(n, 2)),
        inv_sigma=rng.uniform(100.0, 500.0, n),
        K_j=K,
    )


def check_mixed_jacobians(
    factor: gtsam.CustomFactor, pose_keys: list[int], gain_keys: list[int], seed: int, eps: float = 1e-7
) -> list[np.ndarray]:
    """Analytic Jacobians (through GTSAM's linearize) of a factor on poses and 2-vectors against
    central differences: poses perturbed ``T Exp(xi)``, vectors additively."""
    rng = np.random.default_rng(seed)
    ps = poses(len(pose_keys), seed)
    gs = [np.array([1.0 + rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.01)]) for _ in gain_keys]

    def values(ps_: list[gtsam.Pose3], gs_: list[np.ndarray]) -> gtsam.Values:
        v = gtsam.Values()
        for key, p in zip(pose_keys, ps_, strict=True):
            v.insert(key, p)
        for key, g in zip(gain_keys, gs_, strict=True):
            v.insert(key, g)
        return v

    def err(ps_: list[gtsam.Pose3], gs_: list[np.ndarray]) -> np.ndarray:
        return np.asarray(factor.unwhitenedError(values(ps_, gs_)))

    num: list[np.ndarray] = []
    for k in range(len(ps)):
        cols = []
        for d in range(6):
            xi = np.zeros(6)
            xi[d] = eps
            plus, minus = list(ps), list(ps)
            plus[k] = ps[k].compose(gtsam.Pose3.Expmap(xi))
            minus[k] = ps[k].compose(gtsam.Pose3.Expmap(-xi))
            cols.append((err(plus, gs) - err(minus, gs)) / (2 * eps))
        num.append(np.stack(cols, axis=1))
    for k in range(len(gs)):
        cols = []
        for d in range(2):
            plus, minus = [g.copy() for g in gs], [g.copy() for g in gs]
            plus[k][d] += eps
            minus[k][d] -= eps
            cols.append((err(ps, plus) - err(ps, minus)) / (2 * eps))
        num.append(np.stack(cols, axis=1))
    A, _b = factor.linearize(values(ps, gs)).jacobian()
    dims = [6] * len(ps) + [2] * len(gs)
    starts = np.cumsum([0, *dims])
    ana = [A[:, starts[k] : starts[k + 1]] for k in range(len(dims))]
    for k, (a, n) in enumerate(zip(ana, num, strict=True)):
        assert a.shape == n.shape, f"key {k}: shape {a.shape} != {n.shape}"
        scale = max(1.0, float(np.abs(n).max()))
        np.testing.assert_allclose(a, n, rtol=1e-5, atol=1e-6 * scale, err_msg=f"Jacobian of key {k}")
    return ana


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_gained_plane_factor_jacobians(seed: int) -> None:
    m = plane_measurement(60, 2, seed)
    pose_keys = [0, 1, 2]  # target, then two sources
    gain_keys = [gain_key(1), gain_key(2), gain_key(0)]  # the sources' gains, then the target's
    f = gained_factor(0, [1, 2], gain_keys[:2], gain_keys[2], m, robust_unit(60, "none", 1.0))
    J = check_mixed_jacobians(f, pose_keys, gain_keys, seed)
    for s, J_g in enumerate(J[3:5]):  # each source's gain moves only its own rows
        assert np.all(J_g[m.source != s] == 0) and np.abs(J_g[m.source == s]).min() > 0
    assert np.abs(J[5]).min() > 0  # the target's gain moves every depth row


@pytest.mark.parametrize("seed", [6, 7])
def test_gained_photo_factor_jacobians(seed: int) -> None:
    m = photo_measurement(50, 2)
    gain_keys = [gain_key(1), gain_key(2)]
    f = gained_factor(0, [1, 2], gain_keys, None, m, robust_unit(50, "none", 1.0))
    J = check_mixed_jacobians(f, [0, 1, 2], gain_keys, seed)
    assert len(J) == 5  # photometric rows read only the sources' depth


def test_unit_gain_is_the_plain_factor_and_a_gain_moves_points_along_rays() -> None:
    m = plane_measurement(40, 1)
    src = [(np.eye(3), np.array([0.1, 0.0, 0.0]))]
    tgt = (np.eye(3), np.zeros(3))
    r0, *_ = plane_residual(src, tgt, m, False)
    r1, *_ = gained_residual(src, tgt, np.array([[1.0, 0.0]]), np.array([1.0, 0.0]), m, False)
    np.testing.assert_allclose(r1, r0, atol=1e-12)
    X = correct_points(m.X, np.full(40, 1.01), np.full(40, 0.002))
    np.testing.assert_allclose(X[:, 2], (m.X[:, 2] - 0.002) / 1.01)
    np.testing.assert_allclose(np.cross(X, m.X), 0.0, atol=1e-12)  # the same rays
    # a target gain moves the plane, a source offset the point: both change the residual
    r3, *_ = gained_residual(src, tgt, np.array([[1.0, 0.003]]), np.array([1.01, 0.0]), m, False)
    assert np.abs(r3 - r0).min() > 0


GAINS = (1.0, 1.01, 0.99, 1.0)


@pytest.mark.parametrize("seed", [100, 101])
def test_solve_recovers_each_cameras_depth_gain(seed: int) -> None:
    """A forward rig whose cameras read depth 1 % long and short: the poses within the issue's
    target, each gain within 0.002 of the truth (relative to the reference's) and covered by 3
    sigma (a camera whose gain is 1 may be held there, sigma None); holding the gains at 1
    (``depth_gain=False``) leaves the poses worse."""
    scene = make_rig(SyntheticOptions(kind="bar", n_cameras=4, n_frames=2, seed=seed, depth_gains=GAINS))
    assert scene.ground_truth is not None
    calib = calibrate_scene(scene, SolveOptions(seed=seed), prior="scene")
    err = pose_errors(scene.ground_truth, calib.poses(), scene.reference)
    assert err.mean_rot_deg < 0.05 and err.mean_trans_mm < 2.0, err
    for cid, truth in zip(scene.camera_ids, GAINS, strict=True):
        est = calib.cameras[cid]
        assert est.depth_gain is not None
        assert abs(est.depth_gain - truth) < 0.002, (cid, est.depth_gain)
        if cid != scene.reference and truth != 1.0:
            assert est.sigma_depth_gain is not None and np.isfinite(est.sigma_depth_gain), (cid, est)
            assert 0 < est.sigma_depth_gain < 0.005
            assert abs(est.depth_gain - truth) < 3 * est.sigma_depth_gain + 1e-4, (cid, est)
    doc = calibration_from_json(calib.to_json())  # the fields survive the document
    assert doc.cameras["c1"].depth_gain == calib.cameras["c1"].depth_gain
    held = calibrate_scene(scene, SolveOptions(seed=seed, depth_gain=False), prior="scene")
    assert held.cameras["c1"].depth_gain is None
    assert (
        pose_errors(scene.ground_truth, held.poses(), scene.reference).mean_trans_mm > 2 * err.mean_trans_mm
    )


def test_stream_reports_depth_gains() -> None:
    scene = make_rig(SyntheticOptions(kind="bar", n_cameras=4, n_frames=3, seed=102, depth_gains=GAINS))
    assert scene.ground_truth is not None
    calib = calibrate_stream(scene, EngineOptions(), prior="scene")
    err = pose_errors(scene.ground_truth, calib.poses(), scene.reference)
    assert err.mean_trans_mm < 2.0, err
    for cid, truth in zip(scene.camera_ids, GAINS, strict=True):
        est = calib.cameras[cid]
        assert est.depth_gain is not None and abs(est.depth_gain - truth) < 0.002, (cid, est.depth_gain)


def test_held_gains_are_constants_of_the_factor() -> None:
    """A camera whose gain is held (key None) reads depth as measured and adds no variable."""
    m = plane_measurement(40, 2, 8)
    gain_keys = [gain_key(1), gain_key(0)]  # source 1's gain and the target's; source 2 held
    f = gained_factor(0, [1, 2], [gain_keys[0], None], gain_keys[1], m, robust_unit(40, "none", 1.0))
    assert len(f.keys()) == 5
    J = check_mixed_jacobians(f, [0, 1, 2], gain_keys, 8)
    assert np.all(J[3][m.source == 1] == 0)  # source 1's gain moves only its own rows
