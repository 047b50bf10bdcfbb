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
- the sandwich times ``NoiseOptions.sandwich_scale`` in sigma (measured on the sweep's rigs,
  ``benchmarks/sweep.py``, the sandwich alone is 2-3x too small in sigma, median NEES 28 where a
  6-dof chi-square's is 5.3: its tiles are fewer than the error's own degrees of freedom and the
  fit absorbs part of each tile's error), or, where larger in a direction, the linearized
  leave-one-camera-out jackknife :func:`camera_jackknife` as it is: the jackknife measures how
  far the other cameras' data disagree, correlated errors included, and scaled too it made the
  sigmas of a clean rig's far cameras 2-3x their errors (outward rigs of 100 deg lenses);
- plus the **pairs' systematic errors** (:func:`bias_meat`), for what no residual shows (sub-pixel
  bias of the local planes and of the band-passed images, a lens or sensor model error, real
  data's depth and colour out of step): each pair is off by a relative pose of
  ``NoiseOptions.pair_bias_floor_deg`` plus ``NoiseOptions.pair_bias_deg`` for each unit of its
  measured design effect above 1 (:func:`pair_design_effects`: about 1 on a sensor's independent
  noise, 2-8 on a fixed depth pattern), in quadrature (and those angles times the scene depth),
  each joined by its own measured image misregistration beyond the measurement's noise
  (:func:`pair_bias`, :func:`pair_systematic`; the correlation peak's sub-pixel offset of
  :mod:`gmac_graph.solve.status`), independently from pair to pair, carried through the pair's
  information: a camera tied by one pair inherits that pair's error whole, a
  chain adds them up. In the stream, whose estimate integrates more batches than its
  covariance pools, the data's part scales to them by the share that repeats from batch to
  batch (:func:`repeated_share`). The earlier fixed floor per camera (a quarter pixel in every
  direction) made the sigmas of a well-tied camera too large and those of a chain's far end too
  small.

:func:`variance_factor` (the earlier scalar correction) stays for the stats. The cycle rows
re-read the depth residuals (design.md) and stay out.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import project
from gmac_graph.measure.association import FieldOf, Rows, row_factors
from gmac_graph.measure.pair_graph import reachable
from gmac_graph.options import NoiseOptions
from gmac_graph.rig import sigmas_from_cov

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


def source_tiles(
    source: IntArray, X: FloatArray, K: Sequence[FloatArray], tile_px: Callable[[int], float]
) -> IntArray:
    """Each row's tile (:func:`tile_of`) in its source camera ``source[n]``, where its point
    ``X[n]`` (the source's frame) projects."""
    out = np.zeros(len(source), dtype=np.int64)
    for i in (int(x) for x in np.unique(source)):
        on = source == i
        out[on] = tile_of(project(K[i], np.where(X[on, 2:] > 1e-6, X[on], 1.0)), i, tile_px(i))
    return out


def ordered_pairs(source: IntArray, target: IntArray) -> list[IntArray]:
    """The rows of each ordered pair (source, target), each in the rows' order, the pairs in
    (source, target) order: one stable sort instead of a mask over every row per pair."""
    if not len(source):
        return []
    code = source.astype(np.int64) * 65536 + target.astype(np.int64)
    order = np.argsort(code, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(code[order])) + 1)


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


@dataclass(frozen=True)
class _Cells:
    """Rows' scores laid out once for any clustering: per nonzero score value its row, its column
    and the value, in the blocks' order (row-major within each block). A zero adds nothing to a
    cluster's sum (a sum that starts at +0.0 never becomes -0.0, and x + 0.0 is x), so leaving the
    zeros out gives bitwise the same sums: a row touches its own cameras' columns of its block's
    (at 24 cameras 1.7 of 4.2 million cells are nonzero; each array of all 4.2 million was 34 MB,
    above what malloc keeps for reuse, so fresh pages on every call)."""

    rows: IntArray
    cols: IntArray
    weights: FloatArray
    n: int  # rows
    d: int  # columns

    @staticmethod
    def of(scores: FloatArray | ScoreBlocks, dim: int | None = None) -> _Cells:
        blocks, N, d = _blocks(scores)
        d = d if dim is None else dim
        if N == 0:
            z = np.zeros(0, dtype=np.int64)
            return _Cells(z, z, np.zeros(0), 0, d)
        rows, cols, weights, at = [], [], [], 0
        for vals, c in blocks:
            v = np.asarray(vals, dtype=np.float64)
            r, k = np.nonzero(v)  # row-major, as the values' order
            rows.append(r + at)
            cols.append(np.asarray(c, dtype=np.int64)[k])
            weights.append(v[r, k])
            at += len(v)
        return _Cells(np.concatenate(rows), np.concatenate(cols), np.concatenate(weights), N, d)

    def sums(self, clusters: IntArray) -> tuple[IntArray, FloatArray]:
        """The cluster ids and per cluster the sum of its rows' scores (G, d): one bincount over
        (cluster, column) cells."""
        if self.n == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, self.d))
        ids, inv = np.unique(clusters, return_inverse=True)
        G = len(ids)
        cells = inv.reshape(-1).astype(np.int64)[self.rows]  # written in place
        cells *= self.d
        cells += self.cols
        sums = np.bincount(cells, weights=self.weights, minlength=G * self.d)
        S: FloatArray = np.asarray(sums, dtype=np.float64).reshape(G, self.d)
        return ids.astype(np.int64), S


def _cluster_sums(
    scores: FloatArray | ScoreBlocks, clusters: IntArray, dim: int | None = None
) -> tuple[IntArray, FloatArray]:
    """The cluster ids and per cluster the sum of its rows' scores (G, d) (:class:`_Cells`)."""
    return _Cells.of(scores, dim).sums(clusters)


def cluster_meat(scores: FloatArray | ScoreBlocks, clusters: IntArray, dim: int | None = None) -> FloatArray:
    """``sum_g s_g s_g^T`` over the clusters, ``s_g`` the sum of the rows' scores ``scores``
    ((N, d), or blocks of rows that each touch only their block's columns, ``dim`` columns in all)
    with cluster id ``clusters`` (N,), times ``G / (G - 1)`` for ``G`` clusters."""
    ids, S = _cluster_sums(scores, clusters, dim)
    G = len(ids)
    out: FloatArray = S.T @ S * (G / max(G - 1, 1))
    return out


@dataclass(frozen=True)
class ClusterScores:
    """Rows' scores reduced to one sum per cluster, for each of the two-way meat's clusterings (by
    ``a``, by ``b``, by both): all the meat needs of them. Reductions of several sets of rows pool
    into the meat of all their rows (:func:`meat_of`): a cluster seen in several (the same tile in
    several batches) sums over them."""

    ids: tuple[IntArray, IntArray, IntArray]
    sums: tuple[FloatArray, FloatArray, FloatArray]


def both_clusters(a: IntArray, b: IntArray) -> IntArray:
    """One id per (``a``, ``b``) cell, the same in every set of rows (so that reductions pool):
    ``a * 2^32 + b`` for the tile ids of :func:`tile_of` (under 2^31 for fewer than 2,000 cameras).
    The earlier ``a * 1_000_003 + b`` merged cells whose tile ids differ by that stride (35 of
    2,472 cells on a 6-camera rig)."""
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    if len(a) and (int(a.min()) < 0 or int(b.min()) < 0 or int(a.max()) >= 2**31 or int(b.max()) >= 2**32):
        raise ValueError("cluster ids: expected tile ids in [0, 2^31) and [0, 2^32)")
    return (a << 32) | b


def cluster_scores(
    scores: FloatArray | ScoreBlocks, a: IntArray, b: IntArray, dim: int | None = None
) -> ClusterScores:
    """The scores of rows (as :func:`cluster_meat` takes them) clustered by ``a`` and by ``b``
    (N,), reduced."""
    both = both_clusters(a, b)
    cells = _Cells.of(scores, dim)  # laid out once for the three clusterings
    parts = [cells.sums(c) for c in (a, b, both)]
    return ClusterScores((parts[0][0], parts[1][0], parts[2][0]), (parts[0][1], parts[1][1], parts[2][1]))


def meat_of(parts: Sequence[ClusterScores], dim: int) -> FloatArray:
    """The cluster-robust meat of rows clustered two ways (Cameron, Gelbach and Miller): by ``a``
    and by ``b``, less by both, made positive semi-definite, over every reduction in ``parts``
    pooled (``dim``: the columns). A depth row is correlated with the rows that share its source
    camera's pixels and with those that share its target's."""
    M = np.zeros((dim, dim))
    for way, sign in ((0, 1.0), (1, 1.0), (2, -1.0)):
        ids = [p.ids[way] for p in parts if len(p.ids[way])]
        if ids:
            S = np.concatenate([p.sums[way] for p in parts if len(p.ids[way])])
            M += sign * cluster_meat(S, np.concatenate(ids), dim)
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    out: FloatArray = (V * np.clip(w, 0.0, None)) @ V.T
    return out


def two_way_meat(
    scores: FloatArray | ScoreBlocks, a: IntArray, b: IntArray, dim: int | None = None
) -> FloatArray:
    """:func:`meat_of` the rows' scores (as :func:`cluster_meat` takes them) clustered by ``a``
    and ``b`` (N,)."""
    d = _blocks(scores)[2] if dim is None else dim
    return meat_of([cluster_scores(scores, a, b, d)], d)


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
    cov_used: FloatArray | None = None,
) -> list[FloatArray | None]:
    """Per camera the leave-one-camera-out jackknife covariance (6x6) of its pose, linearized at the
    solution: deleting camera ``d`` takes the information and the gradient of every pair it is in
    out of the total (``H``, ``g``: data and priors, over the columns ``used``; ``pairs``: each
    pair's ``(H_p, g_p)``; ``columns[c]``: camera c's columns, its pose's 6 first) and moves the
    others by one Gauss-Newton step ``delta_d = H_(-d)^-1 g_(-d)``. Camera c's covariance is the
    weighted jackknife (after Hinkley's, the HC2 sandwich's counterpart) ``sum_d (1 - h_dc)
    (delta_dc - mean)(delta_dc - mean)^T`` over the deletions of neither c nor the reference (the
    mean weighted alike), ``1 - h_dc`` the share of c's information that deletion ``d`` leaves (6
    over the trace of c's covariance without d whitened by its covariance with every camera): for
    m deletions alike ``1 - 1/m``, the plain jackknife's ``(m - 1) / m``; a deletion that takes
    away most of what holds c (one way round a ring) moves it far and counts little. None with
    fewer than 2.
    Where the pairs disagree among themselves (a systematic error that differs from pair to pair,
    real data's depth and colour out of step), the estimate moves with the deletion although every
    pair's residuals look like noise; the sandwich cannot see that."""
    n = len(columns)
    at = {int(k): i for i, k in enumerate(used)}
    try:  # ``cov_used``: that inverse where the caller has it
        cov_all = np.linalg.inv(H[np.ix_(used, used)]) if cov_used is None else cov_used
    except np.linalg.LinAlgError:
        return [None] * n
    info: dict[int, FloatArray] = {}  # each camera's pose information with every camera present
    for c in range(n):
        if all(int(k) in at for k in columns[c][:6]):
            full_pos = np.array([at[int(k)] for k in columns[c][:6]])
            info[c] = np.linalg.inv(cov_all[np.ix_(full_pos, full_pos)])
    moved: dict[int, list[tuple[float, FloatArray]]] = {c: [] for c in range(n)}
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
            cov_d = np.linalg.inv(Hd[np.ix_(keep, keep)])
        except np.linalg.LinAlgError:
            continue
        step = cov_d @ gd[keep]
        at_d = {int(k): i for i, k in enumerate(keep)}
        # a camera the deletion cuts off from the reference is held by its prior alone: its move
        # would measure the prior's pull, not the data's spread (a chain of cameras, cut anywhere)
        linked = reachable([p for p in pairs if d not in p], reference, n)
        for c in range(n):
            if c in (d, reference) or c not in linked or c not in info:
                continue
            pos = np.array([at_d[int(k)] for k in columns[c][:6]])
            kept = 6.0 / float(np.trace(info[c] @ cov_d[np.ix_(pos, pos)]))
            moved[c].append((min(1.0, kept), step[pos]))
    out: list[FloatArray | None] = []
    for c in range(n):
        if len(moved[c]) < 2:
            out.append(None)
            continue
        out.append(jackknife_covariance([x[1] for x in moved[c]], [x[0] for x in moved[c]]))
    return out


def jackknife_covariance(moves: Sequence[FloatArray], weights: Sequence[float] | None = None) -> FloatArray:
    """The jackknife covariance ``sum_d w_d (x_d - mean)(x_d - mean)^T`` of an estimate over its
    ``m`` (>= 2) deletions ``moves`` (each the estimate without one cluster), the mean weighted by
    ``weights`` too (a pull common to every deletion is not spread); without weights the plain
    jackknife's ``(m - 1) / m`` each."""
    X = np.array(moves)
    w = np.full(len(X), (len(X) - 1) / len(X)) if weights is None else np.asarray(weights, dtype=np.float64)
    Xc = X - (w @ X) / w.sum()
    out: FloatArray = (Xc * w[:, None]).T @ Xc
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


def pair_systematic(noise: NoiseOptions, shift_px: float, fx: float, design_effect: float) -> float:
    """A pair's systematic relative-pose error (rad) for a pair of design effect ``design_effect``:
    :func:`pair_bias` at ``noise.pair_bias_floor_deg`` once, plus :func:`pair_bias` at
    ``noise.pair_bias_deg`` for each unit of design effect above 1, in quadrature."""
    floor = pair_bias(noise.pair_bias_floor_deg, shift_px, noise.shift_noise_px, fx)
    per_unit = pair_bias(noise.pair_bias_deg, shift_px, noise.shift_noise_px, fx)
    return float(np.sqrt(floor**2 + per_unit**2 * (max(1.0, design_effect) - 1.0)))


def repeated_share(pooled: FloatArray, apart: FloatArray, batches: int) -> float:
    """How much of a camera's data scatter repeats from batch to batch, 0-1: its sandwich over
    ``batches`` batches with each tile's scores summed over them (``pooled``, 6x6) against the same
    with every batch's tiles apart (``apart``). An error that repeats in every batch (a sensor's
    fixed pattern, the same scene) sums over the batches and makes the pooled ``batches`` times the
    apart; one independent from batch to batch makes them equal: ``(tr(apart^-1 pooled) / 6 - 1) /
    (batches - 1)``, clipped; 1 (nothing averages) where either is not positive definite."""
    P = 0.5 * (pooled + pooled.T)
    A = 0.5 * (apart + apart.T)
    if batches < 2 or not (np.all(np.isfinite(P)) and np.all(np.isfinite(A))):
        return 1.0
    if np.linalg.eigvalsh(A)[0] <= 0 or np.linalg.eigvalsh(P)[0] <= 0:
        return 1.0
    ratio = float(np.trace(np.linalg.solve(A, P))) / len(P)
    return float(np.clip((ratio - 1.0) / (batches - 1), 0.0, 1.0))


def pair_shifts(evidence: Mapping[tuple[int, int], Any]) -> dict[tuple[int, int], float]:
    """Each unordered pair's measured misregistration (px): the larger of its two directions'
    sub-pixel correlation peak offsets ``shift_px`` (:class:`gmac_graph.solve.status.PairEvidence`,
    ordered pairs), where finite."""
    out: dict[tuple[int, int], float] = {}
    for (i, j), e in evidence.items():
        if np.isfinite(e.shift_px):
            key = (min(i, j), max(i, j))
            out[key] = max(out.get(key, 0.0), float(e.shift_px))
    return out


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


def smooth_depth_error(
    source: IntArray, target: IntArray, cell: IntArray, rel: FloatArray, n: int, min_rows: int = 12
) -> dict[int, float]:
    """Per camera the smooth relative depth error its pairs' residuals show (a fixed pattern):
    per ordered pair, the variance over the source camera's image tiles ``cell`` of the mean
    relative depth residual ``rel`` (residual over depth) less what the rows' own scatter gives the
    means (tiles of at least ``min_rows`` rows, rows beyond 4 robust sigmas left out), that pair's
    smooth variance shared by its two cameras; a camera's the median over its pairs, halved
    (square root: a relative error). 0 where no pair has 4 such tiles."""
    per: dict[int, list[float]] = {c: [] for c in range(n)}
    for sel in ordered_pairs(source, target):
        r, t = rel[sel], cell[sel]
        s = robust_sigma(r)
        keep = np.abs(r - np.median(r)) <= 4.0 * s if s > 0 else np.ones(len(r), dtype=bool)
        r, t = r[keep], t[keep]
        _ids, inv, cnt = np.unique(t, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        sq = np.bincount(inv, weights=r * r)
        full = cnt >= min_rows
        if int(full.sum()) < 4:
            continue
        m = sums[full] / cnt[full]
        w = np.maximum(sq[full] / cnt[full] - m * m, 0.0) * cnt[full] / (cnt[full] - 1)
        v = max(0.0, float(np.var(m, ddof=1)) - float(np.mean(w / cnt[full])))
        i, j = int(source[sel[0]]), int(target[sel[0]])
        per[i].append(v)
        per[j].append(v)
    return {c: float(np.sqrt(0.5 * np.median(v))) if v else 0.0 for c, v in per.items()}


PAIR_CODE = 100_000  # an unordered camera pair (i < j) as one integer: i * PAIR_CODE + j


@dataclass(frozen=True)
class Term:
    """One data factor of the covariance with each of its rows' clusters (by the source camera's
    pixel, ``a``, and by the target's, ``b``) and the unordered camera pair each row belongs to
    (``pairs``, as ``i * PAIR_CODE + j``, i < j)."""

    factor: Any
    a: IntArray
    b: IntArray
    pairs: IntArray


def pair_code(i: int, j: int) -> int:
    return min(i, j) * PAIR_CODE + max(i, j)


def row_terms(
    rows: Rows,
    K: list[FloatArray],
    tile_px: Callable[[int], float],
    key_of: Callable[[int], int],
    kernel: str,
    k: float,
    weight: float = 1.0,
    gain_of: Callable[[int], int | None] | None = None,
    field_of: FieldOf | None = None,
) -> list[Term]:
    """The rows' factors (:func:`gmac_graph.measure.association.row_factors`: one per target camera,
    or one per ordered pair where live depth-scale fields split them), each row clustered by its
    tile (``tile_px(c)`` wide, :func:`tile_of`) in the source camera, where its point projects, and
    in the target, where it lands."""
    out: list[Term] = []
    if not len(rows):
        return out
    names = ("source", "target", "X", "uv0", "level", "grad", "inv_sigma")
    for j in (int(x) for x in np.unique(rows.target)):
        sel = rows.target == j
        sub = replace(rows, **{f: getattr(rows, f)[sel] for f in names})
        src = sub.source.astype(np.int64)
        a = source_tiles(src, np.asarray(sub.X, dtype=np.float64), K, tile_px)
        b = tile_of(np.asarray(sub.uv0, dtype=np.float64), j, tile_px(j))
        codes = np.minimum(src, j) * PAIR_CODE + np.maximum(src, j)
        g = row_factors(sub, key_of, K, kernel, k, weight, gain_of=gain_of, field_of=field_of)
        if g.size() == 1:  # one factor, its rows in the rows' order
            out.append(Term(g.at(0), a, b, codes))
            continue
        sources = [int(x) for x in np.unique(src)]  # one factor per source, in order
        assert g.size() == len(sources)
        for f, i in enumerate(sources):
            on = src == i
            out.append(Term(g.at(f), a[on], b[on], codes[on]))
    return out


@dataclass
class Linearized:
    """A set of terms linearized (:func:`linearize_terms`): per unordered pair its information and
    gradient over the columns it touches (``idx``, ``H_p``, ``g_p``), the rows' scores reduced per
    cluster, and the rows. Several pool (:func:`combine`) as if their rows were one set."""

    pairs: dict[int, tuple[IntArray, FloatArray, FloatArray]]
    scores: ClusterScores | None
    rows: int
    design_effect: dict[int, float] = field(default_factory=dict)  # per pair, :func:`pair_design_effects`


def _columns(pose_keys: list[int], gain_keys: list[int | None]) -> tuple[dict[int, tuple[int, int]], int]:
    """Each variable's first column and dimension: camera c's pose at 6c, its gain at 6n + 2c."""
    n = len(pose_keys)
    col: dict[int, tuple[int, int]] = {int(key): (6 * c, 6) for c, key in enumerate(pose_keys)}
    for c, key in enumerate(gain_keys):
        if key is not None:
            col[int(key)] = (6 * n + 2 * c, 2)
    return col, 8 * n


def _local(
    factor: Any, values: gtsam.Values, col: dict[int, tuple[int, int]], known: dict[int, int]
) -> tuple[FloatArray, IntArray, FloatArray]:
    """The factor's whitened Jacobian over its own columns (no dense (rows, D) copy), those
    columns, and its whitened residual."""
    lin = factor.linearize(values)
    A, r = lin.jacobian()
    blocks, cols, at = [], [], 0
    for key in (int(k) for k in lin.keys()):  # noqa: SIM118
        if key in known:
            at += known[key]
            continue
        start, dim = col[key]
        blocks.append(A[:, at : at + dim])
        cols.append(np.arange(start, start + dim))
        at += dim
    if not blocks:
        return np.zeros((len(r), 0)), np.zeros(0, dtype=np.int64), r
    return np.concatenate(blocks, axis=1), np.concatenate(cols), r


def linearize_terms(
    terms: Sequence[Term],
    values: gtsam.Values,
    pose_keys: list[int],
    gain_keys: list[int | None],
    known: dict[int, int] | None = None,
) -> Linearized:
    """``terms`` linearized at ``values``: camera c's pose is ``pose_keys[c]``, its depth gain
    ``gain_keys[c]`` (None: no gain column); ``known`` (key -> dimension): variables counted as
    known at their value (their Jacobian columns left out)."""
    col, D = _columns(pose_keys, gain_keys)
    skip = known or {}
    pairs: dict[int, tuple[FloatArray, FloatArray]] = {}
    scores: ScoreBlocks = []  # each factor's rows' scores over its own columns
    ca: list[IntArray] = []
    cb: list[IntArray] = []
    per_pair: dict[int, list[tuple[FloatArray, IntArray, IntArray, IntArray]]] = {}
    for t in terms:
        A, cols, r = _local(t.factor, values, col, skip)
        s = A * r[:, None]
        scores.append((s, cols))
        ca.append(t.a)
        cb.append(t.b)
        cell = np.ix_(cols, cols)
        for code in (int(x) for x in np.unique(t.pairs)):
            on = t.pairs == code
            sub, s_on = (A, s) if on.all() else (A[on], s[on])
            if code not in pairs:
                pairs[code] = (np.zeros((D, D)), np.zeros(D))
            Hp, gp = pairs[code]
            Hp[cell] += sub.T @ sub
            gp[cols] += s_on.sum(axis=0)
            per_pair.setdefault(code, []).append((s_on, cols, t.a[on], t.b[on]))
    compact: dict[int, tuple[IntArray, FloatArray, FloatArray]] = {}
    for code, (Hp, gp) in pairs.items():
        idx = np.flatnonzero(np.diag(Hp) > 0)
        compact[code] = (idx, Hp[np.ix_(idx, idx)], gp[idx])
    if not scores:
        return Linearized(compact, None, 0)
    reduced = cluster_scores(scores, np.concatenate(ca), np.concatenate(cb), D)
    deff = pair_design_effects(per_pair, compact)
    return Linearized(compact, reduced, int(sum(len(x) for x, _c in scores)), deff)


def pair_design_effects(
    blocks: dict[int, list[tuple[FloatArray, IntArray, IntArray, IntArray]]],
    compact: dict[int, tuple[IntArray, FloatArray, FloatArray]],
) -> dict[int, float]:
    """Per camera pair, how much more its estimate scatters by its rows' scores clustered two ways
    by image tiles (as :func:`meat_of`) than with every row independent: ``tr(H_p^+ M_tiles) /
    tr(H_p^+ M_rows)`` over the pair's columns. ``blocks[code]``: the pair's rows as blocks of
    scores with their columns and their tiles in the source and in the target camera;
    ``compact[code]``: the pair's columns and information. About 1 where the residuals are
    independent pixel to pixel (a sensor's noise); several times that where the error moves
    together over a tile (a depth sensor's fixed pattern): such an error also spans more than a
    tile and the fit absorbs part of it, what no residual shows (:func:`combine` scales the pair's
    systematic error by its square root)."""
    out: dict[int, float] = {}
    for code, parts in blocks.items():
        idx, Hp, _g = compact[code]
        k = len(idx)
        S = np.zeros((sum(len(x[0]) for x in parts), k))  # the pair's scores over its own columns
        at = 0
        for s_rows, cols, _a, _b in parts:
            keep = np.isin(cols, idx)  # a column without information carries no score either
            S[at : at + len(s_rows), np.searchsorted(idx, cols[keep])] = s_rows[:, keep]
            at += len(s_rows)
        a = np.concatenate([x[2] for x in parts])
        b = np.concatenate([x[3] for x in parts])
        M_tiles = two_way_meat(S, a, b, k)
        Hi = np.linalg.pinv(Hp, rcond=1e-9)
        den = float(np.trace(Hi @ (S.T @ S)))
        out[code] = float(np.trace(Hi @ M_tiles)) / den if den > 0 else 1.0
    return out


@dataclass
class Covariances:
    """What :func:`combine` gives: per camera the published 6x6 covariance ([rot, trans]; NaN
    where the information is singular) and the 2x2 of its depth gain (None without a gain column),
    each camera's two parts before they are added (the data's scatter: the sandwich scaled, or the
    jackknife where larger; and the pairs' systematic error), each pair's systematic error (rad)
    and design effect, the clusters and the rows, and (with ``integrated``) per camera the share of
    its data's scatter that repeats from batch to batch."""

    cov: list[FloatArray]
    gain_cov: list[FloatArray | None]
    parts: dict[int, tuple[FloatArray, FloatArray]] = field(default_factory=dict)
    pair_bias_rad: dict[tuple[int, int], float] = field(default_factory=dict)
    design_effect: dict[tuple[int, int], float] = field(default_factory=dict)
    clusters: int = 0
    rows: int = 0
    repeated: dict[int, float] = field(default_factory=dict)  # per camera, :func:`repeated_share`


def parts_stats(scatter: FloatArray, bias: FloatArray) -> dict[str, float]:
    """The 1-sigma (largest axis) of a camera's covariance parts (:attr:`Covariances.parts`)."""
    s_rot, s_trans = sigmas_from_cov(scatter)
    b_rot, b_trans = sigmas_from_cov(bias)
    return {
        "scatter_rot_deg": s_rot,
        "scatter_trans_mm": 1000.0 * s_trans,
        "pair_bias_rot_deg": b_rot,
        "pair_bias_trans_mm": 1000.0 * b_trans,
    }


def combine(
    parts: Sequence[Linearized],
    priors: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    pose_keys: list[int],
    gain_keys: list[int | None],
    reference: int,
    noise: NoiseOptions,
    fx: list[float],
    depth_m: list[float],
    pair_shift: dict[tuple[int, int], float] | None = None,
    known: dict[int, int] | None = None,
    integrated: int | None = None,
) -> Covariances:
    """The covariance model of this module on the data of ``parts`` pooled (the batch solve's rows
    as solved; the stream's recent batches, each linearized once) and ``priors`` linearized at
    ``values`` (columns as :func:`linearize_terms`). ``H`` is the data's and the priors'
    information, the meat the two-way cluster scatter of the data's scores plus the priors'
    information; per camera the sandwich times ``noise.sandwich_scale`` in sigma, raised to the
    leave-one-camera-out jackknife where that is larger, plus the pairs' systematic errors
    (:func:`pair_systematic`: ``noise.pair_bias_floor_deg``, ``noise.pair_bias_deg`` per unit of
    the pair's design effect above 1 (its mean over ``parts``), and each pair's ``pair_shift``
    beyond ``noise.shift_noise_px``, in pixels of the focal ``fx`` of the camera
    :func:`bias_camera` picks; translation by the scene depth ``depth_m`` of that camera).
    ``integrated``: the number of batches the estimate
    integrates where that is more than ``parts`` (the stream, whose estimate holds every batch of
    the epoch while its covariance pools the last few): per camera the data's part scales to that
    many batches by how much of it repeats from batch to batch (:func:`repeated_share`): a
    repeated error stays, an independent one averages down as ``len(parts) / integrated``."""
    n = len(pose_keys)
    col, D = _columns(pose_keys, gain_keys)
    per_pair: dict[tuple[int, int], tuple[FloatArray, FloatArray]] = {}
    for part in parts:
        for code, (idx, Hs, gs) in part.pairs.items():
            key = (code // PAIR_CODE, code % PAIR_CODE)
            if key not in per_pair:
                per_pair[key] = (np.zeros((D, D)), np.zeros(D))
            Hp, gp = per_pair[key]
            Hp[np.ix_(idx, idx)] += Hs
            gp[idx] += gs
    H = sum((Hp for Hp, _gp in per_pair.values()), np.zeros((D, D)))
    H_prior = np.zeros((D, D))
    g_total = sum((gp for _Hp, gp in per_pair.values()), np.zeros(D))
    for f in range(priors.size()):
        A_p, cols_p, r_p = _local(priors.at(f), values, col, known or {})
        H_prior[np.ix_(cols_p, cols_p)] += A_p.T @ A_p
        g_total[cols_p] += A_p.T @ r_p
    reduced = [p.scores for p in parts if p.scores is not None]
    meat = H_prior + (meat_of(reduced, D) if reduced else 0.0)
    m = len(reduced)
    averages = integrated is not None and m > 1 and integrated > m
    # each batch's scores clustered on their own: what the meat would be were nothing repeated
    meat_apart = H_prior + sum((meat_of([r], D) for r in reduced), np.zeros((D, D))) if averages else None
    H_all = H + H_prior
    used = np.flatnonzero(np.diag(H_all) > 0)
    columns = [
        np.array(
            [
                *range(6 * c, 6 * c + 6),
                *((6 * n + 2 * c, 6 * n + 2 * c + 1) if gain_keys[c] is not None else ()),
            ]
        )
        for c in range(n)
    ]
    deffs: dict[tuple[int, int], list[float]] = {}
    for part in parts:
        for code, d in part.design_effect.items():
            deffs.setdefault((code // PAIR_CODE, code % PAIR_CODE), []).append(d)
    deff = {p: float(np.mean(v)) for p, v in deffs.items()}
    bias = {
        (i, j): pair_systematic(
            noise,
            (pair_shift or {}).get((i, j), 0.0),
            fx[bias_camera((i, j), reference)],
            deff.get((i, j), 1.0),
        )
        for (i, j) in per_pair
    }
    meat_bias = bias_meat(per_pair, bias, reference, dict(enumerate(depth_m)), D)
    out = Covariances(
        [np.full((6, 6), np.nan) for _ in range(n)],
        [None] * n,
        pair_bias_rad=bias,
        design_effect=deff,
        clusters=len(np.unique(np.concatenate([r.ids[0] for r in reduced]))) if reduced else 0,
        rows=sum(p.rows for p in parts),
    )
    try:
        Hi = np.linalg.inv(H_all[np.ix_(used, used)])
    except np.linalg.LinAlgError:
        return out
    jack = camera_jackknife(
        H_all, g_total, per_pair, columns, used, reference, cov_used=np.asarray(Hi, dtype=np.float64)
    )
    C = np.full((D, D), np.nan)
    C[np.ix_(used, used)] = Hi @ meat[np.ix_(used, used)] @ Hi
    C_apart = None
    if meat_apart is not None:
        C_apart = np.full((D, D), np.nan)
        C_apart[np.ix_(used, used)] = Hi @ meat_apart[np.ix_(used, used)] @ Hi
    Cb = np.full((D, D), np.nan)
    Cb[np.ix_(used, used)] = Hi @ meat_bias[np.ix_(used, used)] @ Hi
    for c in range(n):
        blk = C[6 * c : 6 * c + 6, 6 * c : 6 * c + 6]
        blk = 0.5 * (blk + blk.T)
        Jc = jack[c]
        scaled = noise.sandwich_scale**2 * blk
        if Jc is not None and np.all(np.isfinite(blk)) and np.all(np.linalg.eigvalsh(blk) > 0):
            scaled = psd_max(scaled, Jc)
        if C_apart is not None and integrated is not None:
            rho = repeated_share(blk, C_apart[6 * c : 6 * c + 6, 6 * c : 6 * c + 6], m)
            scaled = (rho + (1.0 - rho) * m / integrated) * scaled
            out.repeated[c] = rho
        blk_bias = Cb[6 * c : 6 * c + 6, 6 * c : 6 * c + 6]
        blk_bias = 0.5 * (blk_bias + blk_bias.T)
        out.parts[c] = (scaled, blk_bias)
        out.cov[c] = scaled + blk_bias
        if gain_keys[c] is not None:
            g = C[6 * n + 2 * c : 6 * n + 2 * c + 2, 6 * n + 2 * c : 6 * n + 2 * c + 2]
            out.gain_cov[c] = 0.5 * (g + g.T)
    return out
