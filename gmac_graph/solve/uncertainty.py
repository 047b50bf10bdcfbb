"""Covariances that match the errors.

Whitening by the sensor's per-pixel noise alone treats every sampled pixel as independent, and the
marginals then shrink with the number of points while the real error does not (on TUM the 1-sigma
was 0.03 deg against errors of ~0.9 deg). The batch solve's covariance
(:func:`gmac_graph.solve.batch.sandwich_covariances`) is instead

- the **cluster-robust (sandwich) covariance** ``H^-1 M H^-1`` of the estimator as solved: ``H``
  the information of the rows with their weights and robust kernel, ``M`` the scatter of the rows'
  scores ``J^T r`` summed over clusters (:func:`two_way_meat`): image tiles of about the measured
  correlation length of the depth error (7 across the longer side, :func:`tile_of`), the same
  tiles in every frame (a fixed pattern repeats there), by the source camera's pixel and by the
  target's. It needs no noise model to be right: residuals larger than the model, or moving
  together over a tile, count as what they scatter; a weight (the photometric rows' 2) scales ``H``
  and ``M`` alike and adds no information; a keypoint match used in both directions is one cluster
  and counts once;
- the sandwich (or, where larger in a direction, the linearized leave-one-camera-out jackknife
  :func:`camera_jackknife`) times ``NoiseOptions.sandwich_scale`` in sigma: measured on the
  sweep's rigs (``benchmarks/sweep.py``), the sandwich alone is 2-3x too small in sigma (median
  NEES 28 where a 6-dof chi-square's is 5.3): its tiles are fewer than the error's own degrees of
  freedom and the fit absorbs part of each tile's error;
- plus the **pairs' systematic errors** (:func:`bias_meat`), for what no residual shows (sub-pixel
  bias of the local planes and of the band-passed images, a lens or sensor model error, real
  data's depth and colour out of step): each pair is off by a relative pose of
  ``NoiseOptions.pair_bias_deg`` (and that angle times the scene depth) and by its own measured
  image misregistration beyond the measurement's noise (:func:`pair_bias`; the correlation peak's
  sub-pixel offset of :mod:`gmac_graph.solve.status`), independently from pair to pair, carried
  through the pair's information: a camera tied by one pair inherits that pair's error whole, a
  chain adds them up. The earlier fixed floor per camera (a quarter pixel in every direction) made
  the sigmas of a well-tied camera too large and those of a chain's far end too small.

:func:`variance_factor` and :func:`design_effect` (the earlier scalar corrections) stay for the
stats and the tests. The cycle rows re-read the depth residuals (design.md) and stay out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gmac_graph.measure.pair_graph import reachable

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def robust_sigma(r: FloatArray) -> float:
    """1.4826 x the median absolute deviation from the median."""
    if len(r) == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(r - np.median(r))))


def variance_factor(r_whitened: FloatArray) -> float:
    """The squared robust spread of whitened residuals, at least 1."""
    s = robust_sigma(r_whitened)
    return max(1.0, s * s) if np.isfinite(s) else 1.0


def design_effect(
    r: FloatArray, uv: FloatArray, frame: IntArray, cell_px: float = 32.0, min_per_cell: int = 3
) -> float:
    """How many times fewer independent samples residuals ``r`` (N,) at pixels ``uv`` (N, 2) of
    frames ``frame`` (N,) carry than their count, from the scatter of their means over image cells
    of ``cell_px``. Residuals are clipped at 3 robust sigmas first (outliers are the kernel's job)."""
    s = robust_sigma(r)
    if not np.isfinite(s) or s <= 0 or len(r) < 4 * min_per_cell:
        return 1.0
    rc = np.clip(r - np.median(r), -3.0 * s, 3.0 * s)
    cells = (frame.astype(np.int64) * 100000 + (uv[:, 1] // cell_px).astype(np.int64) * 1000
             + (uv[:, 0] // cell_px).astype(np.int64))  # fmt: skip
    _, inv, counts = np.unique(cells, return_inverse=True, return_counts=True)
    ok = counts >= min_per_cell
    if ok.sum() < 4:
        return 1.0
    means = np.bincount(inv, weights=rc)[ok] / counts[ok]
    var_r = float(np.var(rc))
    if var_r <= 0:
        return 1.0
    deff = float(np.sum(counts[ok] * (means - rc.mean()) ** 2) / (ok.sum() - 1) / var_r)
    return float(np.clip(deff, 1.0, float(np.mean(counts[ok]))))


def systematic_floor(median_depth_m: float, relative: float) -> FloatArray:
    """A 6x6 [rot, trans] covariance floor for a camera whose scene sits ``median_depth_m`` away,
    for an unmodelled relative depth error ``relative``: ``relative * depth`` in translation along
    every axis and ``relative`` radians in rotation."""
    t = relative * median_depth_m
    return np.diag([relative**2] * 3 + [t * t] * 3)


def tile_of(uv: FloatArray, camera: int, size_px: float) -> IntArray:
    """A cluster id per pixel ``uv`` (N, 2) of ``camera``: its tile of ``size_px``, the same in
    every frame (a fixed-pattern error repeats in every frame at the same pixels)."""
    t = np.floor(np.clip(uv, 0.0, 1e5) / size_px).astype(np.int64)
    return np.asarray((camera * 1000 + t[:, 1]) * 1000 + t[:, 0], dtype=np.int64)


ScoreBlocks = list[tuple[FloatArray, IntArray]]  # rows' scores by block: (values (m, k), columns (k,))


def _blocks(scores: FloatArray | ScoreBlocks) -> tuple[ScoreBlocks, int, int]:
    """``scores`` as blocks, with their row count and their columns' dimension: a dense (N, d)
    array is one block over its columns that any row touches."""
    if isinstance(scores, np.ndarray):
        live = np.flatnonzero(np.any(scores != 0.0, axis=0))  # a row touches two cameras' columns
        return [(scores[:, live], live)], len(scores), scores.shape[1]
    if not scores:
        return [], 0, 0
    return scores, sum(len(v) for v, _c in scores), int(max(int(c.max()) + 1 for _v, c in scores if len(c)))


def cluster_meat(scores: FloatArray | ScoreBlocks, clusters: IntArray, dim: int | None = None) -> FloatArray:
    """``sum_g s_g s_g^T`` over the clusters, ``s_g`` the sum of the rows' scores ``scores``
    ((N, d), or blocks of rows that each touch only their block's columns, ``dim`` columns in all)
    with cluster id ``clusters`` (N,), times ``G / (G - 1)`` for ``G`` clusters."""
    blocks, N, d = _blocks(scores)
    d = d if dim is None else dim
    if N == 0:
        return np.zeros((d, d))
    _, inv = np.unique(clusters, return_inverse=True)
    G = int(inv.max()) + 1
    # per cluster the sum of its rows' scores: one bincount over (cluster, column) cells
    cells, weights, at = [], [], 0
    for vals, cols in blocks:
        g = inv[at : at + len(vals)]
        at += len(vals)
        cells.append((g[:, None] * d + cols[None, :]).ravel())
        weights.append(np.asarray(vals, dtype=np.float64).ravel())
    S = np.bincount(np.concatenate(cells), weights=np.concatenate(weights), minlength=G * d).reshape(G, d)
    out: FloatArray = S.T @ S * (G / max(G - 1, 1))
    return out


def two_way_meat(
    scores: FloatArray | ScoreBlocks, a: IntArray, b: IntArray, dim: int | None = None
) -> FloatArray:
    """The cluster-robust meat of rows clustered two ways (Cameron, Gelbach and Miller): by ``a``
    and by ``b``, less by both, made positive semi-definite. A depth row is correlated with the rows
    that share its source camera's pixels and with those that share its target's. ``scores`` as
    :func:`cluster_meat` takes them."""
    both = a * 1_000_003 + b
    M = cluster_meat(scores, a, dim) + cluster_meat(scores, b, dim) - cluster_meat(scores, both, dim)
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    out: FloatArray = (V * np.clip(w, 0.0, None)) @ V.T
    return out


def sandwich(H: FloatArray, meat: FloatArray, free: list[int]) -> list[FloatArray]:
    """Per camera the 6x6 block of ``H^-1 meat H^-1`` over the ``free`` cameras' blocks of the
    (6n, 6n) bread ``H`` (data and priors) and meat; NaN for the others."""
    n = H.shape[0] // 6
    out = [np.full((6, 6), np.nan) for _ in range(n)]
    if not free:
        return out
    idx = np.concatenate([np.arange(6 * c, 6 * c + 6) for c in free])
    Hf = H[np.ix_(idx, idx)]
    try:
        Hi = np.linalg.inv(Hf)
    except np.linalg.LinAlgError:
        return out
    C = Hi @ meat[np.ix_(idx, idx)] @ Hi
    for k, c in enumerate(free):
        out[c] = 0.5 * (C[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] + C[6 * k : 6 * k + 6, 6 * k : 6 * k + 6].T)
    return out


def camera_jackknife(
    H: FloatArray,
    g: FloatArray,
    pairs: dict[tuple[int, int], tuple[FloatArray, FloatArray]],
    columns: list[IntArray],
    used: IntArray,
    reference: int,
) -> list[FloatArray | None]:
    """Per camera the leave-one-camera-out jackknife covariance (6x6) of its pose, linearized at the
    solution: deleting camera ``d`` takes the information and the gradient of every pair it is in
    out of the total (``H``, ``g``: data and priors, over the columns ``used``; ``pairs``: each
    pair's ``(H_p, g_p)``; ``columns[c]``: camera c's columns, its pose's 6 first) and moves the
    others by one Gauss-Newton step ``H_(-d)^-1 g_(-d)``. The cameras' estimates over the ``m``
    deletions of neither the camera nor the reference give ``(m - 1) / m sum (x_d - mean)^2``; None
    with fewer than 2. Where the pairs disagree among themselves (a systematic error that differs
    from pair to pair, real data's depth and colour out of step), the estimate moves with the
    deletion although every pair's residuals look like noise; the sandwich cannot see that."""
    n = len(columns)
    moved: dict[int, list[FloatArray]] = {c: [] for c in range(n)}
    for d in range(n):
        mine = [p for p in pairs if d in p]
        if d == reference or not mine:
            continue
        Hd, gd = H.copy(), g.copy()
        for p in mine:
            Hd -= pairs[p][0]
            gd -= pairs[p][1]
        keep = np.setdiff1d(used, columns[d])
        try:
            step = np.linalg.solve(Hd[np.ix_(keep, keep)], gd[keep])
        except np.linalg.LinAlgError:
            continue
        full = np.zeros(H.shape[0])
        full[keep] = step
        # a camera the deletion cuts off from the reference is held by its prior alone: its move
        # would measure the prior's pull, not the data's spread (a chain of cameras, cut anywhere)
        linked = reachable([p for p in pairs if d not in p], reference, n)
        for c in range(n):
            if c not in (d, reference) and c in linked:
                moved[c].append(full[columns[c][:6]])
    out: list[FloatArray | None] = []
    for c in range(n):
        m = len(moved[c])
        if m < 2:
            out.append(None)
            continue
        X = np.array(moved[c])
        Xc = X - X.mean(axis=0)
        out.append((m - 1) / m * Xc.T @ Xc)
    return out


def psd_max(S: FloatArray, J: FloatArray) -> FloatArray:
    """The covariance at least as large as ``S`` and as ``J`` in every direction: in the frame that
    whitens ``S`` (positive definite), ``J``'s eigenvalues raised to at least 1."""
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    root = (V * np.sqrt(np.clip(w, 1e-30, None))) @ V.T
    inv_root = (V / np.sqrt(np.clip(w, 1e-30, None))) @ V.T
    lam, U = np.linalg.eigh(inv_root @ (0.5 * (J + J.T)) @ inv_root)
    out: FloatArray = root @ (U * np.maximum(lam, 1.0)) @ U.T @ root
    return 0.5 * (out + out.T)


def pair_bias(bias_deg: float, shift_px: float, noise_px: float, fx: float) -> float:
    """A pair's systematic relative-pose error (rad): ``bias_deg`` for what no measurement shows,
    and the pair's measured image misregistration ``shift_px`` beyond its measurement noise
    ``noise_px`` (pixels of a camera of focal ``fx``), added in quadrature."""
    excess = max(0.0, shift_px - noise_px) / fx
    return float(np.hypot(np.radians(bias_deg), excess))


def bias_camera(pair: tuple[int, int], reference: int) -> int:
    """The camera of ``pair`` (i, j) that carries the pair's systematic error: j, or i where j is
    the reference (the gauge holds it)."""
    i, j = pair
    return i if j == reference else j


def bias_meat(
    pairs: dict[tuple[int, int], tuple[FloatArray, FloatArray]],
    bias_rad: dict[tuple[int, int], float],
    reference: int,
    depth_m: dict[int, float],
    dim: int,
) -> FloatArray:
    """The meat of the pairs' systematic errors: pair (i, j) registers as if j (i where j is the
    reference) were off by a relative pose of ``bias_rad`` in every rotation axis and ``bias_rad``
    times that camera's scene depth in every translation axis, independently of the other pairs;
    through the pair's information ``H_p`` that moves the gradient by ``H_p[:, j] beta``, so the
    meat is ``sum_p H_p[:, j] Sigma_p H_p[j, :]`` (``pairs[p] = (H_p, g_p)``; j as
    :func:`bias_camera` picks it). A camera tied by one pair inherits that pair's error whole; one
    tied by many averages theirs; a chain adds them up (an outward ring's far side)."""
    out = np.zeros((dim, dim))  # over every column (``dim``), zero without pairs
    for (i, j), (Hp, _g) in pairs.items():
        cam = bias_camera((i, j), reference)
        b = bias_rad.get((i, j), 0.0)
        G = Hp[:, 6 * cam : 6 * cam + 6] * np.array([b] * 3 + [b * depth_m[cam]] * 3)
        out += G @ G.T
    return out
