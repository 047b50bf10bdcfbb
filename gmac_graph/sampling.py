"""Which pixels and which camera pairs and triplets take part in the solve.

- :func:`sample_pixels`: M pixels of one depth map, spread over the image (every cell of a grid
  gets the same share of the sampling mass) and favouring depth structure (creases, curved
  surfaces: what pins a pose that a flat wall cannot), never next to a depth jump.
- :func:`select_triplets`: the paper's Gamma, triangles of the covisibility graph, best overlap
  first, at most ``max_per_camera`` triplets touching any one camera.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.depth import jump_mask

FloatArray = NDArray[np.float64]


def interior_pixels(
    depth: FloatArray,
    jump_rel: float,
    jump_abs: float,
    margin: int = 2,
    cells: NDArray[np.bool_] | None = None,
) -> NDArray[np.bool_]:
    """Pixels with valid depth whose neighbourhood (``margin`` px) holds no depth jump or hole.
    ``cells`` may pass the map's :func:`jump_mask` when the caller already has it."""
    if cells is None:
        cells = jump_mask(depth, jump_rel, jump_abs)
    # a pixel is interior when all four cells touching it are clean
    ok = np.zeros(depth.shape, dtype=bool)
    ok[1:-1, 1:-1] = cells[:-1, :-1] & cells[1:, 1:] & cells[:-1, 1:] & cells[1:, :-1]
    if margin > 1:
        k = np.ones((2 * margin - 1, 2 * margin - 1), dtype=np.uint8)
        ok = cv2.erode(ok.astype(np.uint8), k, borderValue=0).astype(bool)
    return ok


def structure_score(depth: FloatArray) -> FloatArray:
    """Relative curvature |Laplacian(z)| / z of a lightly smoothed copy: ~0 on planes seen
    head-on, large on creases and curved surfaces."""
    valid = (depth > 0).astype(np.float64)
    num = cv2.GaussianBlur(depth * valid, (0, 0), 2.0)
    den = cv2.GaussianBlur(valid, (0, 0), 2.0)
    sm = np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0.0)
    lap = np.abs(cv2.Laplacian(sm, cv2.CV_64F, ksize=3)) / np.maximum(sm, 1e-3)
    out: FloatArray = np.minimum(lap, np.percentile(lap[valid > 0], 99) if valid.any() else 1.0)
    return out


def sample_pixels(
    depth: FloatArray,
    n: int,
    rng: np.random.Generator,
    structure_weight: float = 0.5,
    grid: tuple[int, int] = (8, 6),
    jump_rel: float = 0.04,
    jump_abs: float = 0.01,
    cells: NDArray[np.bool_] | None = None,
) -> NDArray[np.int64]:
    """Up to ``n`` distinct pixels (n, 2) as integer (column, row) with valid depth, in draw
    order (so the first m of them are a draw of m). ``cells``: the map's jump mask, if known."""
    H, W = depth.shape
    ok = interior_pixels(depth, jump_rel, jump_abs, cells=cells)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    rows, cols = np.divmod(idx, W)
    gx, gy = grid
    cell = (rows * gy // H) * gx + (cols * gx // W)
    counts = np.bincount(cell, minlength=gx * gy).astype(np.float64)
    score = structure_score(depth).reshape(-1)[idx]
    score_sum = np.bincount(cell, weights=score, minlength=gx * gy)
    uniform = 1.0 / counts[cell]
    structured = np.where(score_sum[cell] > 0, score / np.maximum(score_sum[cell], 1e-12), uniform)
    weight = (1 - structure_weight) * uniform + structure_weight * structured
    # Gumbel top-k: a weighted draw without replacement in O(N)
    keys = np.log(np.maximum(weight, 1e-300)) - np.log(-np.log(rng.uniform(1e-12, 1.0, size=len(idx))))
    k = min(n, len(idx))
    pick = np.argpartition(-keys, k - 1)[:k] if k < len(idx) else np.arange(len(idx))
    # in draw order: any prefix is itself a weighted draw without replacement of that size
    pick = pick[np.argsort(-keys[pick], kind="stable")]
    return np.stack([cols[pick], rows[pick]], axis=1).astype(np.int64)


def select_triplets(
    overlap: dict[tuple[int, int], float], n_cameras: int, min_overlap: float, max_per_camera: int
) -> list[tuple[int, int, int]]:
    """Triangles (i, j, k) of the covisibility graph. ``overlap[(a, b)]`` is the share of a's
    samples seen consistently by b; an edge needs both directions above ``min_overlap``. Best
    weakest-edge first; each camera in at most ``max_per_camera`` triplets."""

    def edge(a: int, b: int) -> float:
        return min(overlap.get((a, b), 0.0), overlap.get((b, a), 0.0))

    candidates = []
    for i, j, k in itertools.combinations(range(n_cameras), 3):
        score = min(edge(i, j), edge(j, k), edge(i, k))
        if score >= min_overlap:
            candidates.append((score, (i, j, k)))
    candidates.sort(key=lambda c: -c[0])
    used = np.zeros(n_cameras, dtype=int)
    out = []
    for _score, tri in candidates:
        if all(used[c] < max_per_camera for c in tri):
            out.append(tri)
            for c in tri:
                used[c] += 1
    return out
