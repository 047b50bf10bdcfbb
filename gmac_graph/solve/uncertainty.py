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
- plus a **systematic floor** per camera for what no residual shows (sub-pixel bias of the local
  planes and of the band-passed images, a lens model error): ``NoiseOptions.systematic_px`` of the
  camera's angular resolution in rotation, and that angle times its median scene depth in
  translation (:func:`systematic_floor`).

:func:`variance_factor` and :func:`design_effect` (the earlier scalar corrections) stay for the
stats and the tests. The cycle rows re-read the depth residuals (design.md) and stay out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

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


def cluster_meat(scores: FloatArray, clusters: IntArray) -> FloatArray:
    """``sum_g s_g s_g^T`` over the clusters, ``s_g`` the sum of the rows' scores ``scores`` (N, d)
    with cluster id ``clusters`` (N,), times ``G / (G - 1)`` for ``G`` clusters."""
    if len(scores) == 0:
        return np.zeros((scores.shape[1], scores.shape[1]))
    _, inv = np.unique(clusters, return_inverse=True)
    G = int(inv.max()) + 1
    S = np.zeros((G, scores.shape[1]))
    np.add.at(S, inv, scores)
    out: FloatArray = S.T @ S * (G / max(G - 1, 1))
    return out


def two_way_meat(scores: FloatArray, a: IntArray, b: IntArray) -> FloatArray:
    """The cluster-robust meat of rows clustered two ways (Cameron, Gelbach and Miller): by ``a``
    and by ``b``, less by both, made positive semi-definite. A depth row is correlated with the rows
    that share its source camera's pixels and with those that share its target's."""
    both = a * 1_000_003 + b
    M = cluster_meat(scores, a) + cluster_meat(scores, b) - cluster_meat(scores, both)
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
