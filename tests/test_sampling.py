from __future__ import annotations

import numpy as np

from gmac_graph.sampling import sample_pixels, select_triplets


def test_samples_are_valid_spread_and_favour_structure():
    H, W = 120, 160
    _, uu = np.mgrid[0:H, 0:W]
    D = np.full((H, W), 2.0)
    # a crease (structure), planes elsewhere, a hole at the bottom right
    D += 0.003 * np.abs(uu - 50)  # a crease (a ridge line) at column 50
    D[90:, 120:] = 0.0
    px = sample_pixels(D, 600, np.random.default_rng(0), structure_weight=0.8)
    assert len(px) == 600 and len(np.unique(px, axis=0)) == 600
    assert np.all(D[px[:, 1], px[:, 0]] > 0)
    # no sample next to the hole
    assert not np.any((px[:, 0] >= 118) & (px[:, 1] >= 88))
    # spread: every quadrant gets samples
    for r0, c0 in [(0, 0), (0, 80), (60, 0), (60, 80)]:
        inq = (px[:, 1] >= r0) & (px[:, 1] < r0 + 60) & (px[:, 0] >= c0) & (px[:, 0] < c0 + 80)
        assert inq.sum() > 40
    near_crease = np.abs(px[:, 0] - 50) <= 3
    assert near_crease.mean() > 2.0 * (7 / W)  # far more than its share of the image
    # deterministic for a seed
    np.testing.assert_array_equal(px, sample_pixels(D, 600, np.random.default_rng(0), structure_weight=0.8))


def test_triplets_are_triangles_best_first_and_bounded():
    ov = {}

    def both(a, b, v):
        ov[(a, b)] = v
        ov[(b, a)] = v

    both(0, 1, 0.9)
    both(1, 2, 0.8)
    both(0, 2, 0.7)
    both(2, 3, 0.6)
    both(1, 3, 0.5)
    both(0, 3, 0.02)  # below the overlap threshold
    tris = select_triplets(ov, 4, 0.05, max_per_camera=5)
    assert tris[0] == (0, 1, 2)
    assert (1, 2, 3) in tris
    assert all(0 not in t or 3 not in t for t in tris)
    assert len(select_triplets(ov, 4, 0.05, max_per_camera=1)) == 1
