"""Depth gain and offset variables (issue 20): the gained factors' Jacobians against central
differences (poses on the manifold, gains in the plane), the gains' effect on the residual, and the
solve and the stream recovering per-camera gains on several seeds."""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
import pytest

from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.depth_gain import (
    FieldBasis,
    FieldRows,
    correct_points,
    field_key,
    gain_key,
    gained_factor,
    gained_residual,
)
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
    factor: gtsam.CustomFactor,
    pose_keys: list[int],
    gain_keys: list[int],
    seed: int,
    eps: float = 1e-7,
    field_keys: tuple[list[int], int] = ([], 0),
) -> list[np.ndarray]:
    """Analytic Jacobians (through GTSAM's linearize) of a factor on poses, 2-vectors (gains) and
    ``field_keys``' k-vectors (fields, after the gains) against central differences: poses
    perturbed ``T Exp(xi)``, vectors additively."""
    rng = np.random.default_rng(seed)
    ps = poses(len(pose_keys), seed)
    gs = [np.array([1.0 + rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.01)]) for _ in gain_keys]
    gs += [rng.normal(scale=0.003, size=field_keys[1]) for _ in field_keys[0]]
    gain_keys = [*gain_keys, *field_keys[0]]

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
        for d in range(len(gs[k])):
            plus, minus = [g.copy() for g in gs], [g.copy() for g in gs]
            plus[k][d] += eps
            minus[k][d] -= eps
            cols.append((err(ps, plus) - err(ps, minus)) / (2 * eps))
        num.append(np.stack(cols, axis=1))
    A, _b = factor.linearize(values(ps, gs)).jacobian()
    dims = [6] * len(ps) + [len(g) for g in gs]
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


@pytest.mark.parametrize("seed", [3, 4])
def test_depth_field_factor_jacobians(seed: int) -> None:
    """The depth-scale fields' Jacobians (two sources' and the target's, a third source without
    one) against central differences; each moves only the rows that read it."""
    m = plane_measurement(80, 3, seed)
    basis = FieldBasis(640, 480, (3, 4))
    rng = np.random.default_rng(seed)
    B_src = basis(rng.uniform([0, 0], [639, 479], (80, 2)))
    fields = FieldRows([field_key(1), None, field_key(3)], field_key(0), B_src, basis(m.uv0))
    gain_keys = [gain_key(1), gain_key(2), gain_key(3), gain_key(0)]
    f = gained_factor(0, [1, 2, 3], gain_keys[:3], gain_keys[3], m, robust_unit(80, "none", 1.0), fields)
    field_keys = [field_key(1), field_key(3), field_key(0)]
    J = check_mixed_jacobians(f, [0, 1, 2, 3], gain_keys, seed, field_keys=(field_keys, basis.size))
    J_f1, J_f3, J_f0 = J[8:11]
    assert np.all(J_f1[m.source != 0] == 0) and np.abs(J_f1[m.source == 0]).max() > 0
    assert np.all(J_f3[m.source != 2] == 0) and np.abs(J_f3[m.source == 2]).max() > 0
    assert np.abs(J_f0).max() > 0


def test_field_basis_is_centred_and_spans_the_image() -> None:
    """Each basis function has mean 0 over the image (the gain carries the mean), the functions
    sum to 0, and a knot's own function peaks there."""
    basis = FieldBasis(640, 480, (3, 4))
    v, u = np.mgrid[0:480, 0:640]
    B = basis(np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64))
    assert B.shape == (640 * 480, 12)
    np.testing.assert_allclose(B.mean(axis=0), 0.0, atol=2e-3)
    np.testing.assert_allclose(B.sum(axis=1), 0.0, atol=1e-12)
    corner = basis(np.array([[0.0, 0.0], [639.0, 479.0]]))
    assert np.argmax(corner[0]) == 0 and np.argmax(corner[1]) == 11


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


FIELD_SEEDS = (100, 101, 102, 103)


def _field_errors(
    seed: int, artefacts: tuple[str, ...]
) -> tuple[tuple[float, float], tuple[float, float], Any]:
    """(rot deg, trans mm) without and with the depth-scale field on an inward rig of 4, and the
    field solve's stats."""
    scene = make_rig(
        SyntheticOptions(
            kind="inward", n_cameras=4, n_frames=2, seed=seed, artefacts=artefacts, correlated_noise=False
        )
    )
    assert scene.ground_truth is not None
    out = []
    stats = None
    for on in (False, True):
        calib = calibrate_scene(scene, SolveOptions(seed=seed, depth_field=on), prior="scene")
        err = pose_errors(scene.ground_truth, calib.poses(), scene.reference)
        out.append((err.mean_rot_deg, err.mean_trans_mm))
        stats = calib.stats
    return out[0], out[1], stats


def test_depth_field_absorbs_a_fixed_pattern_and_leaves_a_clean_rig() -> None:
    """Rigs whose sensors carry the generator's fixed pattern (a smooth 0.3 % relative depth-scale
    field per camera, the same every frame; no other artefact): over four seeds the field's solve
    ends closer to the truth in rotation and translation than the gains alone (each camera's field
    estimated, none held); on the same rigs without the pattern every field is held (the test
    finds none) and the poses are those of the solve without the field."""
    without, with_field = [], []
    for seed in FIELD_SEEDS:
        off, on, stats = _field_errors(seed, ("correlated",))
        without.append(off)
        with_field.append(on)
        assert stats is not None and len(stats["depth_field"]["cameras"]) == 4, stats.get("depth_field")
    w0, w1 = np.mean(without, axis=0), np.mean(with_field, axis=0)
    assert w1[0] < w0[0] and w1[1] < 0.85 * w0[1], (without, with_field)
    for seed in FIELD_SEEDS[:2]:
        off, on, stats = _field_errors(seed, ())
        assert stats is not None and stats["depth_field"]["cameras"] == {}, stats["depth_field"]
        assert on[0] <= off[0] + 1e-3 and on[1] <= off[1] + 0.05, (seed, off, on)
