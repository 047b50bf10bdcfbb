"""Sigmas that match the errors: the batch solve's covariance on rigs with spatially correlated
depth error (a fixed pattern per camera and per-frame noise correlated over pixels), checked by
the NEES against the ground truth; and the pieces of gmac_graph.solve.uncertainty on known inputs."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gmac_graph.geometry import pose_from_matrix
from gmac_graph.rig import batch_from_scene
from gmac_graph.solve.batch import solve_batch
from gmac_graph.solve.uncertainty import (
    design_effect,
    sandwich,
    systematic_floor,
    tile_of,
    two_way_meat,
    variance_factor,
)
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

CHI2_6_95 = 12.59


def nees_of(kind: str, seed: int) -> list[float]:
    scene = make_rig(SyntheticOptions(kind=kind, seed=seed, n_frames=1, artefacts=("correlated",)))
    res = solve_batch(batch_from_scene(scene), [scene.priors[c] for c in scene.camera_ids])
    out = []
    for c, cid in enumerate(scene.camera_ids):
        if cid == scene.reference:
            continue
        est = pose_from_matrix(res.T_ref_cam[c])
        d = np.asarray(gtsam.Pose3.Logmap(est.inverse().compose(pose_from_matrix(scene.ground_truth[cid]))))
        out.append(float(d @ np.linalg.solve(res.cov[c], d)))
    return out


@pytest.fixture(scope="module")
def nees() -> np.ndarray:
    return np.array(
        [x for kind, seed in (("inward", 0), ("inward", 1), ("bar", 2)) for x in nees_of(kind, seed)]
    )


def test_nees_within_the_chi_square_bound(nees):
    """80 % or more of the cameras' 6-dof NEES lie under the 95 % chi-square bound ..."""
    assert np.mean(nees <= CHI2_6_95) >= 0.8, nees


def test_sigmas_three_times_too_small_would_fail(nees):
    """... and with every sigma 3x smaller (covariance / 9) they would not: the check has teeth."""
    assert np.mean(9.0 * nees <= CHI2_6_95) < 0.8, nees


def test_nees_median_is_two_sided(nees):
    """The median NEES lies between 2 and 12 (a 6-dof chi-square's is 5.3): sigmas neither too
    small nor inflated; with every sigma 3x larger (covariance x 9) it would fall below 2."""
    assert 2.0 <= float(np.median(nees)) <= 12.0, nees
    assert float(np.median(nees / 9.0)) < 2.0, nees


def test_sandwich_counts_what_residuals_scatter():
    """Independent rows: the meat is their information (the sandwich is then H^-1). Rows of a
    cluster that share their Jacobian (neighbouring pixels) and their error count as one row of
    the cluster's weight: about 20x the meat of independent ones. Weighting every row by 2 changes
    nothing (H x4, M x16)."""
    rng = np.random.default_rng(3)
    n_rows, d, m = 20000, 6, 20
    cl = np.arange(n_rows, dtype=np.int64) // m
    J = rng.standard_normal((n_rows // m, d))[cl] + 0.1 * rng.standard_normal((n_rows, d))
    H = J.T @ J
    independent = rng.standard_normal(n_rows)
    M = two_way_meat(J * independent[:, None], cl, cl)
    np.testing.assert_allclose(np.diag(M), np.diag(H), rtol=0.15)
    shared = rng.standard_normal(n_rows // m)[cl]
    M_shared = two_way_meat(J * shared[:, None], cl, cl)
    assert 12.0 < float(np.median(np.diag(M_shared) / np.diag(H))) < 30.0
    Hb = np.zeros((12, 12))
    Hb[:6, :6], Hb[6:, 6:] = H, np.eye(6)
    Mb = np.zeros((12, 12))
    Mb[:6, :6], Mb[6:, 6:] = M, np.eye(6)
    C1 = sandwich(Hb, Mb, [0, 1])
    np.testing.assert_allclose(np.diag(C1[0]), 1.0 / np.diag(H), rtol=0.3)
    np.testing.assert_allclose(sandwich(4.0 * Hb, 16.0 * Mb, [0, 1])[0], C1[0], rtol=1e-9)
    t = tile_of(np.array([[0.0, 0.0], [45.0, 10.0], [46.0, 10.0]]), 2, 45.7)
    assert t[0] == t[1] != t[2]


def test_meat_of_score_blocks_is_the_meat_of_their_dense_rows():
    """Rows that each touch a few columns (a pair's two cameras), given as blocks over their own
    columns, give the meat of the same rows written out over every column."""
    rng = np.random.default_rng(5)
    dim, blocks, dense = 18, [], []
    for cols in (np.arange(0, 12), np.arange(6, 18), np.r_[0:6, 12:18], np.arange(0, 12)):
        vals = rng.standard_normal((300, len(cols)))
        blocks.append((vals, cols))
        full = np.zeros((300, dim))
        full[:, cols] = vals
        dense.append(full)
    a = rng.integers(0, 40, 1200)
    b = rng.integers(0, 25, 1200)
    M_dense = two_way_meat(np.concatenate(dense), a, b)
    M_blocks = two_way_meat(blocks, a, b, dim)
    np.testing.assert_allclose(M_blocks, M_dense, rtol=1e-10, atol=1e-10 * float(np.max(np.abs(M_dense))))
    assert float(np.max(np.abs(M_dense))) > 0.0


def test_design_effect_sees_correlated_residuals():
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(0, 640, 4000), rng.uniform(0, 480, 4000)], axis=1)
    frame = np.zeros(4000, dtype=np.int64)
    independent = rng.standard_normal(4000)
    assert design_effect(independent, uv, frame) < 1.5
    # one offset shared by every point of a 32 px cell: the cell moves as one
    cell = (uv[:, 1] // 32).astype(int) * 100 + (uv[:, 0] // 32).astype(int)
    shared = rng.standard_normal(cell.max() + 1)[cell] + 0.3 * rng.standard_normal(4000)
    assert design_effect(shared, uv, frame) > 5.0


def test_variance_factor_and_floor():
    rng = np.random.default_rng(1)
    assert variance_factor(rng.standard_normal(5000)) == pytest.approx(1.0, abs=0.1)
    assert variance_factor(3.0 * rng.standard_normal(5000)) == pytest.approx(9.0, rel=0.1)
    assert variance_factor(0.2 * rng.standard_normal(5000)) == 1.0  # never below the sensor model
    F = systematic_floor(2.0, 0.001)
    np.testing.assert_allclose(np.sqrt(np.diag(F)), [0.001] * 3 + [0.002] * 3)
