"""Sigmas that match the errors: the batch solve's covariance on rigs with spatially correlated
depth error (a fixed pattern per camera and per-frame noise correlated over pixels), checked by
the NEES against the ground truth, and the stream's (the same model on its recent batches) both
ways; and the pieces of gmac_graph.solve.uncertainty on known inputs."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gmac_graph.geometry import pose_from_matrix
from gmac_graph.options import NoiseOptions
from gmac_graph.rig import batch_from_scene, rig_batch
from gmac_graph.solve.batch import solve_batch
from gmac_graph.solve.engine import Engine
from gmac_graph.solve.status import published_status
from gmac_graph.solve.uncertainty import (
    both_clusters,
    camera_jackknife,
    cluster_scores,
    meat_of,
    pair_bias,
    pair_design_effects,
    pair_systematic,
    repeated_share,
    sandwich,
    smooth_depth_error,
    systematic_floor,
    tile_of,
    two_way_meat,
    variance_factor,
)
from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream, make_rig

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


def stream_nees_of(kind: str, seed: int, batches: int = 6) -> list[float]:
    """Every non-reference camera's 6-dof NEES under the stream's published covariance, on every
    version from the third on: a still rig at 320x240 with correlated depth error, one frame per
    batch (fresh objects and noise, the sensors' fixed pattern the same), as ``gmac calibrate
    --stream`` feeds it."""
    opts = SyntheticOptions(
        kind=kind, seed=seed, n_frames=1, width=320, height=240, fx=262.5, artefacts=("correlated",)
    )
    stream = SyntheticStream(opts)
    scene = stream.scene()
    ids, K = scene.camera_ids, [c.K for c in scene.cameras]
    assert scene.priors is not None
    engine = Engine(ids, K, 0, [scene.priors[c] for c in ids])
    out = []
    try:
        for k in range(batches):
            frame, gt = stream.batch(k)
            engine.add_batch(
                rig_batch(ids, K, 0, [frame.depths[c] for c in ids], [frame.images[c] for c in ids])
            )
            est = engine.estimate
            assert est is not None
            if k < 2:
                continue
            for c, cid in enumerate(ids[1:], start=1):
                d = np.asarray(
                    gtsam.Pose3.Logmap(
                        pose_from_matrix(est.T_ref_cam[c]).inverse().compose(pose_from_matrix(gt[cid]))
                    )
                )
                out.append(float(d @ np.linalg.solve(est.cov[c], d)))
    finally:
        stream.close()
    return out


@pytest.fixture(scope="module")
def stream_nees() -> np.ndarray:
    return np.array([x for kind, seed in (("inward", 0), ("bar", 1)) for x in stream_nees_of(kind, seed)])


def test_stream_sigmas_are_two_sided(stream_nees):
    """The stream publishes the batch solve's covariance model on its recent batches: 80 % or more
    of the cameras' NEES under the 95 % bound, the median between 2 and 12. With every sigma 3x
    smaller (covariance / 9) fewer than 80 % would be under the bound; 3x larger (covariance x 9),
    the median would fall below 2: the check fails both ways. (The iSAM2 marginals with a 0.5 px
    floor that the stream published before gave a median of 0.34 here.)"""
    assert np.mean(stream_nees <= CHI2_6_95) >= 0.8, stream_nees
    assert 2.0 <= float(np.median(stream_nees)) <= 12.0, stream_nees
    assert np.mean(9.0 * stream_nees <= CHI2_6_95) < 0.8, stream_nees
    assert float(np.median(stream_nees / 9.0)) < 2.0, stream_nees


def test_repeated_share_tells_an_error_repeated_in_every_batch_from_an_independent_one():
    """Four batches of rows over the same tiles: where each tile's error is the same in every batch
    (a fixed pattern) the meat with the tiles pooled over the batches is 4x the meat with each
    batch apart (share 1: nothing averages over more batches); where it is drawn afresh per batch
    they are about equal (share near 0)."""
    rng = np.random.default_rng(11)
    m, n_rows, d, tiles = 4, 2000, 6, 50
    a = rng.integers(0, tiles, n_rows)
    b = rng.integers(0, tiles, n_rows)
    J = rng.normal(size=(n_rows, d))
    fixed = rng.normal(size=tiles)[a]
    shares = {}
    for name, repeated in (("fixed", True), ("fresh", False)):
        parts = []
        for _ in range(m):
            r = fixed if repeated else rng.normal(size=tiles)[a]
            parts.append(cluster_scores(J * r[:, None], a, b, d))
        pooled = meat_of(parts, d)
        apart = sum((meat_of([p], d) for p in parts), np.zeros((d, d)))
        shares[name] = repeated_share(pooled, apart, m)
    assert shares["fixed"] > 0.8, shares
    assert shares["fresh"] < 0.25, shares
    assert repeated_share(np.eye(d), np.full((d, d), np.nan), m) == 1.0


def test_pair_systematic_follows_the_design_effect():
    """A pair's systematic error is the floor where its rows are independent (design effect 1 or
    less) and grows with the design effect beyond it; with the floor at the per-unit angle it is
    that angle times the design effect's square root (the earlier model)."""
    noise = NoiseOptions(pair_bias_floor_deg=0.012, pair_bias_deg=0.032)
    fx = 500.0
    clean = pair_systematic(noise, 0.0, fx, 0.9)
    assert clean == pytest.approx(np.radians(0.012))
    assert pair_systematic(noise, 0.0, fx, 1.0) == pytest.approx(clean)
    pattern = pair_systematic(noise, 0.0, fx, 3.0)
    assert pattern == pytest.approx(np.hypot(np.radians(0.012), np.radians(0.032) * np.sqrt(2.0)))
    same = NoiseOptions(pair_bias_floor_deg=0.024, pair_bias_deg=0.024)
    for deff in (1.0, 2.5, 6.0):
        for shift in (0.0, 2.0):
            assert pair_systematic(same, shift, fx, deff) == pytest.approx(
                pair_bias(0.024, shift, same.shift_noise_px, fx) * np.sqrt(deff)
            )


def test_meat_pools_over_reductions():
    """The meat of rows reduced per cluster in two sets (two batches whose tiles repeat) is the
    meat of all their rows together: an error that repeats in the same tile counts once."""
    rng = np.random.default_rng(5)
    n_rows, d = 3000, 6
    a = rng.integers(0, 40, n_rows)
    b = rng.integers(0, 40, n_rows) + 100
    scores = rng.standard_normal((n_rows, d))
    whole = two_way_meat(scores, a, b)
    half = n_rows // 2
    parts = [
        cluster_scores(scores[:half], a[:half], b[:half]),
        cluster_scores(scores[half:], a[half:], b[half:]),
    ]
    np.testing.assert_allclose(meat_of(parts, d), whole, rtol=1e-9, atol=1e-9)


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


def test_both_clusters_keep_every_cell_apart() -> None:
    """Each (source tile, target tile) cell its own id, the same in every set of rows: tiles of
    cameras 0 and 1 (``tile_of``) whose ids differ by the old stride 1,000,003 stay apart."""
    a = np.array([1, 0, 1], dtype=np.int64)
    b = np.array([1_000_000, 2_000_003, 1_000_000], dtype=np.int64)  # camera 1's and 2's tiles
    ids = both_clusters(a, b)
    assert ids[0] != ids[1] and ids[0] == ids[2]
    assert np.array_equal(both_clusters(a[:1], b[:1]), ids[:1])  # pools across reductions
    with pytest.raises(ValueError, match="tile ids"):
        both_clusters(np.array([-1]), np.array([0]))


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


def test_pair_design_effect_sees_residuals_that_move_together():
    """A pair's design effect: about 1 where each row's residual is its own; about the tile's row
    count where the rows of a tile (neighbouring pixels, about the same Jacobian) share one error;
    each pair its own, with both in one reduction."""
    rng = np.random.default_rng(0)
    n_rows, m = 6000, 15
    tile = np.arange(n_rows, dtype=np.int64) // m
    J = rng.standard_normal((n_rows // m, 6))[tile] + 0.1 * rng.standard_normal((n_rows, 6))
    cols = np.arange(6, dtype=np.int64)
    shared = rng.standard_normal(n_rows // m)[tile] + 0.2 * rng.standard_normal(n_rows)
    independent = rng.standard_normal(n_rows)
    s_shared, s_indep = J * shared[:, None], J * independent[:, None]
    H = J.T @ J
    compact = {1: (cols, H, np.zeros(6)), 2: (cols, H, np.zeros(6))}
    blocks = {1: [(s_shared, cols, tile, tile + 10_000)], 2: [(s_indep, cols, tile, tile + 10_000)]}
    deff = pair_design_effects(blocks, compact)
    assert 0.5 * m < deff[1] < 1.5 * m, deff
    assert 0.7 < deff[2] < 1.4, deff
    # the pair's rows split over two factors (its two directions) give the same figure
    half = n_rows // 2
    split = [(s_shared[:half], cols, tile[:half], tile[:half] + 10_000),
             (s_shared[half:], cols, tile[half:], tile[half:] + 10_000)]  # fmt: skip
    assert pair_design_effects({1: split}, compact)[1] == pytest.approx(deff[1], rel=1e-9)


def test_design_effect_raises_the_systematic_error_of_a_fixed_depth_pattern():
    """On the same rig with and without the depth sensors' fixed pattern, the solve's pairs' design
    effects (the batch solve's stats) are about 1 without it and larger with it, and so are the
    pairs' systematic errors (the pair bias grows with the design effect's square root) and each
    camera's smooth relative depth error as its pairs' residuals show it."""
    out = {}
    for arts in ((), ("correlated",)):
        scene = make_rig(
            SyntheticOptions(kind="outward", n_cameras=4, fov_deg=100.0, seed=3, n_frames=2, width=320,
                             height=240, fx=262.5, artefacts=arts, prior_rot_deg=1.1, prior_trans_m=0.05)
        )  # fmt: skip
        res = solve_batch(batch_from_scene(scene), [scene.priors[c] for c in scene.camera_ids])
        unc = res.stats["uncertainty"]
        out[arts] = (
            np.median(list(unc["design_effect_per_pair"].values())),
            np.median(list(unc["pair_bias_deg_per_pair"].values())),
            np.median(list(unc["depth_pattern_per_camera"].values())),
        )
    (clean_deff, clean_bias, clean_eps), (pattern_deff, pattern_bias, pattern_eps) = (
        out[()],
        out[("correlated",)],
    )
    assert 0.6 < clean_deff < 1.6, out
    assert pattern_deff > 1.5 * clean_deff, out
    assert pattern_bias > 1.2 * clean_bias, out
    # the smooth relative depth error each camera's pairs show: the pattern's 0.3 %, of which the
    # residuals keep a share, against about nothing without it
    assert clean_eps < 5e-4 and pattern_eps > 3.0 * clean_eps and pattern_eps > 8e-4, out


def test_variance_factor_and_floor():
    rng = np.random.default_rng(1)
    assert variance_factor(rng.standard_normal(5000)) == pytest.approx(1.0, abs=0.1)
    assert variance_factor(3.0 * rng.standard_normal(5000)) == pytest.approx(9.0, rel=0.1)
    assert variance_factor(0.2 * rng.standard_normal(5000)) == 1.0  # never below the sensor model
    F = systematic_floor(2.0, 0.001)
    np.testing.assert_allclose(np.sqrt(np.diag(F)), [0.001] * 3 + [0.002] * 3)


def _linear_pairs(n: int, links: list[tuple[int, int]], seed: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """A linear rig problem: camera c's 6 columns, each pair a relative-pose measurement with a
    misfit, a weak prior on every camera and a gauge on camera 0; the total information, gradient
    and each pair's (H_p, g_p)."""
    rng = np.random.default_rng(seed)
    D = 6 * n
    pairs = {}
    for i, j in links:
        A = np.zeros((6, D))
        A[:, 6 * i : 6 * i + 6] = -np.eye(6)
        A[:, 6 * j : 6 * j + 6] = np.eye(6)
        r = rng.normal(0.0, 0.01, 6)
        pairs[(i, j)] = (1e4 * A.T @ A, 1e4 * A.T @ r)
    H = 1e-2 * np.eye(D)  # the priors: weak
    H[:6, :6] += 1e8 * np.eye(6)  # the gauge
    g = np.zeros(D)
    for Hp, gp in pairs.values():
        H, g = H + Hp, g + gp
    return H, g, pairs


def test_jackknife_skips_deletions_that_cut_a_camera_off() -> None:
    """Deleting a camera of a chain leaves the cameras beyond it held by their priors alone: their
    moves would measure the priors' pull (here 1e6 times the data's), so those deletions give them
    no sample; a closed ring keeps every camera linked and gives each its samples."""
    n = 4
    columns = [np.arange(6 * c, 6 * c + 6) for c in range(n)]
    used = np.arange(6 * n)
    H, g, pairs = _linear_pairs(n, [(0, 1), (1, 2), (2, 3)], seed=3)
    jack = camera_jackknife(H, g, pairs, columns, used, reference=0)
    # camera 1: deleting 2 or 3 leaves it linked (2 samples); camera 2: only deleting 3 does (1
    # sample, too few); camera 3: every deletion cuts it off
    assert jack[1] is not None and jack[2] is None and jack[3] is None
    H, g, pairs = _linear_pairs(n, [(0, 1), (1, 2), (2, 3), (3, 0)], seed=3)
    jack = camera_jackknife(H, g, pairs, columns, used, reference=0)
    assert all(jack[c] is not None for c in (1, 2, 3))
    # the moves are the data's: a misfit of 0.01 per pair moves a camera by a few times that, not
    # by the prior's 1e6-fold pull
    assert max(float(np.sqrt(np.linalg.eigvalsh(jack[c]).max())) for c in (1, 2, 3)) < 0.1


def _plain_jackknife(H, g, pairs, n, c, reference=0):
    """The unweighted jackknife ``(m - 1) / m sum (x_d - mean)^2`` of camera c (the oracle)."""
    moves = []
    for d in range(n):
        if d in (c, reference):
            continue
        keep = np.setdiff1d(np.arange(6 * n), np.arange(6 * d, 6 * d + 6))
        Hd, gd = H.copy(), g.copy()
        for p, (Hp, gp) in pairs.items():
            if d in p:
                Hd, gd = Hd - Hp, gd - gp
        step = np.zeros(6 * n)
        step[keep] = np.linalg.solve(Hd[np.ix_(keep, keep)], gd[keep])
        moves.append(step[6 * c : 6 * c + 6])
    X = np.array(moves)
    Xc = X - X.mean(axis=0)
    return (len(X) - 1) / len(X) * Xc.T @ Xc


def test_jackknife_weighs_each_deletion_by_the_information_it_leaves() -> None:
    """On a ring of 8, deleting a neighbour of camera 3 leaves it held only the long way round: that
    deletion moves it far and, weighted by the share of its information left, counts less than in
    the plain jackknife; where every camera sees every other, the deletions weigh alike and the
    weighted jackknife is the plain one to within the weights' spread."""
    n = 8
    columns = [np.arange(6 * c, 6 * c + 6) for c in range(n)]
    used = np.arange(6 * n)
    ring = [(c, (c + 1) % n) for c in range(n)]
    H, g, pairs = _linear_pairs(n, ring, seed=4)
    weighted = camera_jackknife(H, g, pairs, columns, used, reference=0)[3]
    plain = _plain_jackknife(H, g, pairs, n, 3)
    assert np.trace(weighted) < 0.8 * np.trace(plain), (np.trace(weighted), np.trace(plain))
    complete = [(i, j) for i in range(n) for j in range(i + 1, n)]
    H, g, pairs = _linear_pairs(n, complete, seed=4)
    weighted = camera_jackknife(H, g, pairs, columns, used, reference=0)[3]
    plain = _plain_jackknife(H, g, pairs, n, 3)
    assert 0.8 < np.trace(weighted) / np.trace(plain) < 1.25, (np.trace(weighted), np.trace(plain))


def test_published_uncertainty_beyond_the_bounds_makes_a_camera_weak() -> None:
    """A camera ``ok`` by its data alone whose published covariance puts 2 sigma beyond the bounds
    (0.5 deg / 20 mm) is ``weak``, named with that direction; one within them stays ``ok``, and a
    camera already flagged keeps its own status and reason."""
    ids = ["c0", "c1", "c2", "c3"]
    T = [np.eye(4) for _ in ids]

    def cov(sigma_rot_deg: float, sigma_trans_m: float) -> np.ndarray:
        return np.diag([np.radians(sigma_rot_deg) ** 2] * 3 + [sigma_trans_m**2] * 3)

    status = {
        "c0": {"status": "reference"},
        "c1": {"status": "ok"},
        "c2": {"status": "ok"},
        "c3": {"status": "inconsistent", "reason": "its images disagree"},
    }
    covs = [np.zeros((6, 6)), cov(0.05, 0.012), cov(0.05, 0.008), cov(1.0, 0.1)]
    out = published_status(status, covs, T, ids, 0.5, 0.02, 2.0)
    assert out["c1"]["status"] == "weak" and out["c1"]["weakest"]["kind"] == "translation"
    assert "published" in out["c1"]["reason"] and "0.024 m" in out["c1"]["reason"], out["c1"]["reason"]
    assert out["c2"]["status"] == "ok"
    assert out["c3"] == status["c3"] and out["c0"] == status["c0"]
    assert status["c1"]["status"] == "ok"  # the input is not changed
    rot = published_status({"c1": {"status": "ok"}}, [cov(0.3, 0.001)], [np.eye(4)], ["c1"], 0.5, 0.02, 2.0)
    assert rot["c1"]["status"] == "weak" and rot["c1"]["weakest"]["kind"] == "rotation"


def test_smooth_depth_error_sees_a_fixed_pattern_not_the_noise() -> None:
    """Per camera, the smooth relative depth error its pairs' residuals show: rows of two cameras'
    pairs with a common relative offset per image tile (a fixed pattern of 0.2 % per tile) on top
    of each row's own noise (1 %) give about the pattern's share per camera; the noise alone gives
    about 0 (its share of the tile means is taken out)."""
    rng = np.random.default_rng(4)
    n_rows, tiles = 8000, 40
    cell = rng.integers(0, tiles, n_rows).astype(np.int64)
    source = np.where(np.arange(n_rows) < n_rows // 2, 0, 1).astype(np.int64)
    target = 1 - source
    noise = 0.01 * rng.standard_normal(n_rows)
    offsets = 0.002 * rng.standard_normal((2, tiles))
    pattern = offsets[source, cell]
    with_pattern = smooth_depth_error(source, target, cell, noise + pattern, 2)
    without = smooth_depth_error(source, target, cell, noise, 2)
    # each pair's tile means vary by the pattern (0.002): shared by its two cameras, 0.002 / sqrt(2)
    for c in (0, 1):
        assert 0.6 * 0.002 / np.sqrt(2) < with_pattern[c] < 1.5 * 0.002 / np.sqrt(2), with_pattern
        assert without[c] < 0.4 * 0.002 / np.sqrt(2), without
