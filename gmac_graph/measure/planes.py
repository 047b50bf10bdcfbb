"""The depth measurement model of the batch solve, the engine and the priors: local plane fits,
sampled source points and their association to another camera at one estimate.

Association decides which points count and freezes the target's depth around each landing pixel
as a plane (:mod:`gmac_graph.factors.plane`); nothing downstream re-tests validity, so the cost LM
sees does not change under it (docs/method.md).

Everything here works on the sampled points only (no whole-image filtering), so that one batch of
six 640x480 depth maps costs a few milliseconds: a point's depth, its slope and whether it sits on
one clean surface all come from a least-squares plane over a small window around it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.factors.plane import PlaneMeasurement, plane_residual
from gmac_graph.geometry import backproject, matrix_from_pose, pose_from_matrix, project
from gmac_graph.options import NoiseOptions

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class PlaneFit:
    """Planes ``z = a + b du + c dv`` fitted around integer pixel centres."""

    a: FloatArray  # (N,) depth at the centre (metres)
    slope: FloatArray  # (N, 2) metres per pixel along u and v
    rms: FloatArray  # (N,) fit residual over the window's valid pixels (metres)
    valid: BoolArray  # (N,) inside the image with enough valid pixels in the window


@functools.cache
def _window(radius: int, width: int) -> tuple[FloatArray, FloatArray, IntArray, float]:
    """A (2r+1)^2 window's pixel offsets ``du``, ``dv`` (row-major over v, then u), their linear
    offsets in an image ``width`` wide, and ``du . du`` (= ``dv . dv``): made once per shape."""
    d = np.arange(-radius, radius + 1)
    dv, du = (g.ravel().astype(np.float64) for g in np.meshgrid(d, d, indexing="ij"))
    for a in (du, dv):
        a.flags.writeable = False
    offs = (dv * width + du).astype(np.int64)
    offs.flags.writeable = False
    return du, dv, offs, float(du @ du)


def fit_planes(
    depth: FloatArray, frame: IntArray, centre: IntArray, radius: int, min_valid: float = 0.6
) -> PlaneFit:
    """Fit a plane to ``depth[frame]`` over the (2r+1)^2 window around each integer ``centre``
    (N, 2) as (u, v), by least squares over the window's valid pixels. ``depth`` is (F, H, W)
    metres, 0 where invalid; a window needs ``min_valid`` of its pixels valid (scattered invalid
    pixels, as real sensors give, cost a few pixels of a window, not the window)."""
    _, H, W = depth.shape
    du, dv, offs, s2 = _window(radius, W)
    cu, cv = centre[:, 0], centre[:, 1]
    inside = (cu >= radius) & (cu < W - radius) & (cv >= radius) & (cv < H - radius)
    # one flat gather: the window's offsets added to each centre's linear index
    base = (frame * H + np.clip(cv, radius, H - 1 - radius)) * W
    base += np.clip(cu, radius, W - 1 - radius)
    vals = depth.reshape(-1).take(base[:, None] + offs)
    w = (vals > 0).astype(np.float64)
    n = w.sum(axis=1)
    k = len(du)
    valid = inside & (n >= min_valid * k)
    # full windows (the common case): 1, du and dv are orthogonal over the window, so the fit is
    # three dot products; windows with invalid pixels solve their weighted normal equations
    coef = np.empty((len(vals), 3))
    coef[:, 0] = vals.mean(axis=1)
    coef[:, 1] = vals @ du / s2
    coef[:, 2] = vals @ dv / s2
    part = np.flatnonzero(valid & (n < k))
    if len(part):
        wp, zp = w[part], vals[part] * w[part]
        Su, Sv = wp @ du, wp @ dv
        Suu, Svv, Suv = wp @ (du * du), wp @ (dv * dv), wp @ (du * dv)
        M = np.empty((len(part), 3, 3))
        M[:, 0, 0], M[:, 0, 1], M[:, 0, 2] = n[part], Su, Sv
        M[:, 1, 0], M[:, 1, 1], M[:, 1, 2] = Su, Suu, Suv
        M[:, 2, 0], M[:, 2, 1], M[:, 2, 2] = Sv, Suv, Svv
        rhs = np.stack([zp.sum(axis=1), zp @ du, zp @ dv], axis=1)
        coef[part] = np.linalg.solve(M, rhs[:, :, None])[:, :, 0]
    # the residual ((vals - a) - b du - c dv) w, in place: the same operations in the same order
    res = vals - coef[:, :1]
    res -= coef[:, 1:2] * du
    res -= coef[:, 2:3] * dv
    res *= w
    rms = np.sqrt(np.einsum("nk,nk->n", res, res) / np.maximum(n, 1.0))
    return PlaneFit(a=coef[:, 0], slope=coef[:, 1:], rms=rms, valid=valid)


class PlaneCache:
    """Plane fits of one camera's depth (F, H, W), computed at a pixel the first time it is asked
    for and kept: the solve re-associates every outer iteration, and its points land on nearly
    the same pixels each time. A full-image map of int32 row numbers (-1: not yet fitted) points
    into the fits made so far, so a lookup is one gather: no sort, no search, and only the pixels
    that points land on are ever fitted (the stream touches a few thousand per batch)."""

    def __init__(self, depth: FloatArray, radius: int) -> None:
        self.depth = depth
        self.radius = radius
        self._row = np.full(depth.size, -1, dtype=np.int32)
        self._vals = np.zeros((0, 5))  # a, slope u, slope v, rms, valid
        self._used = 0

    def fit(self, frame: IntArray, centre: IntArray) -> PlaneFit:
        """The fits at integer ``centre`` (N, 2) of ``frame`` (N,), as :func:`fit_planes` gives."""
        _, H, W = self.depth.shape
        u = np.clip(centre[:, 0], 0, W - 1)
        v = np.clip(centre[:, 1], 0, H - 1)
        lin = (frame * H + v) * W + u
        row = self._row[lin]
        missing = row < 0
        if missing.any():
            new = np.unique(lin[missing])  # several points may land on one pixel
            f_t, rem = np.divmod(new, H * W)
            v_t, u_t = np.divmod(rem, W)
            fit = fit_planes(self.depth, f_t, np.stack([u_t, v_t], axis=1), self.radius)
            end = self._used + len(new)
            if end > len(self._vals):  # grow by doubling: appends stay amortized O(1)
                grown = np.zeros((max(2 * len(self._vals), end, 1024), 5))
                grown[: self._used] = self._vals[: self._used]
                self._vals = grown
            self._vals[self._used : end] = np.column_stack([fit.a, fit.slope, fit.rms, fit.valid])
            self._row[new] = np.arange(self._used, end, dtype=np.int32)
            self._used = end
            row = self._row[lin]
        got = self._vals[row]
        inside = (centre[:, 0] == u) & (centre[:, 1] == v)
        return PlaneFit(a=got[:, 0], slope=got[:, 1:3], rms=got[:, 3], valid=(got[:, 4] > 0.5) & inside)


def clean_surface(fit: PlaneFit, focal: float, noise: NoiseOptions, max_slope: float = 3.0) -> BoolArray:
    """Windows on one smooth, not grazing surface: the plane explains the window to about the
    sensor's noise, and its slope stays under ``max_slope`` (depth change per lateral metre)."""
    sigma = noise.depth_sigma(fit.a)
    lateral_m_per_px = np.maximum(fit.a, 1e-6) / focal
    slope = np.linalg.norm(fit.slope, axis=1) / lateral_m_per_px
    out: BoolArray = fit.valid & (fit.rms < 2.0 * sigma + 0.001) & (slope < max_slope)
    return out


@dataclass(frozen=True)
class SourcePoints:
    """Points of one camera lifted with its fitted depth."""

    frame: IntArray  # (N,)
    uv: FloatArray  # (N, 2) integer pixel centres
    X: FloatArray  # (N, 3) metres, camera axes
    sigma: FloatArray  # (N,) sensor depth noise (metres)


def sample_sources(
    depth: FloatArray,
    K: FloatArray,
    n_per_frame: int,
    radius: int,
    noise: NoiseOptions,
    rng: np.random.Generator,
    normal_space: bool = False,
) -> SourcePoints:
    """Up to ``n_per_frame`` points per frame on clean surfaces, spread over a jittered grid
    (``normal_space``: drawn evenly over the directions of their surface normals)."""
    F, H, W = depth.shape
    frames, uvs = [], []
    for f in range(F):
        # twice the wanted number of jittered grid cells: some fall on holes or edges
        n_cells = 2 * n_per_frame
        step = max(1.0, float(np.sqrt((W - 2 * radius) * (H - 2 * radius) / n_cells)))
        gu = np.arange(radius, W - radius, step)
        gv = np.arange(radius, H - radius, step)
        cu, cv = np.meshgrid(gu, gv)
        u = cu.ravel() + rng.uniform(0, step, cu.size)
        v = cv.ravel() + rng.uniform(0, step, cv.size)
        uv = np.stack([np.minimum(u, W - 1 - radius), np.minimum(v, H - 1 - radius)], axis=1)
        uvs.append(np.round(uv).astype(np.int64))
        frames.append(np.full(len(uv), f, dtype=np.int64))
    frame = np.concatenate(frames)
    centre = np.concatenate(uvs)
    fit = fit_planes(depth, frame, centre, radius)
    ok = np.flatnonzero(clean_surface(fit, float(K[0, 0]), noise))
    # normal-space sampling (as for ICP): the clean windows are binned by the direction of their
    # surface normal and drawn round-robin over the bins, so that the few points on surfaces
    # facing other ways (the sides of objects) are kept beside the many on the floor and walls,
    # which alone leave the sliding directions free
    ok = rng.permutation(ok)
    if normal_space:
        ok = _normal_space_order(ok, fit, float(K[0, 0]), rng)
    per_frame = [ok[frame[ok] == f][:n_per_frame] for f in range(F)]
    # interleaved by rank, so that any prefix (a pair's cap) spans the image and every frame
    rank = np.concatenate([np.arange(len(k)) for k in per_frame])
    keep = np.concatenate(per_frame)[np.argsort(rank, kind="stable")]
    uv = centre[keep].astype(np.float64)
    z = fit.a[keep]
    return SourcePoints(frame=frame[keep], uv=uv, X=backproject(K, uv, z), sigma=noise.depth_sigma(z))


def _normal_space_order(ok: IntArray, fit: PlaneFit, fx: float, rng: np.random.Generator) -> IntArray:
    """``ok`` reordered round-robin over bins of surface-normal direction."""
    z_ok = np.maximum(fit.a[ok], 1e-6)
    nrm = np.stack([-fit.slope[ok, 0] * fx / z_ok, -fit.slope[ok, 1] * fx / z_ok, np.ones(len(ok))], axis=1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    az = np.floor((np.arctan2(nrm[:, 1], nrm[:, 0]) + np.pi) / (2 * np.pi) * 8).astype(np.int64) % 8
    tilt = np.minimum((np.arccos(np.clip(nrm[:, 2], -1, 1)) / (np.pi / 2) * 4).astype(np.int64), 3)
    bins = np.where(tilt == 0, 0, tilt * 8 + az)
    order = rng.permutation(len(ok))
    # each point's rank within its bin in the permuted order: one stable sort by bin
    by_bin = np.argsort(bins[order], kind="stable")
    sorted_bins = bins[order][by_bin]
    first = np.searchsorted(sorted_bins, sorted_bins, side="left")
    rank_in_bin = np.empty(len(ok), dtype=np.int64)
    rank_in_bin[order[by_bin]] = np.arange(len(ok)) - first
    out: IntArray = ok[np.lexsort((rng.random(len(ok)), rank_in_bin))]
    return out


@dataclass(frozen=True)
class PairPoints:
    """The points of source i associated into target j at one estimate."""

    X: FloatArray  # (M, 3) in i's axes
    uv0: FloatArray  # (M, 2) landing pixel in j
    z0: FloatArray  # (M,) j's plane at uv0
    grad: FloatArray  # (M, 2)
    inv_sigma: FloatArray  # (M,)
    raw_m: FloatArray  # (M,) depth residual at association (metres)
    index: IntArray  # (M,) which of the source's points (rows of its SourcePoints)


@dataclass(frozen=True)
class PairCheck:
    """How well one ordered pair agrees at the estimate: ``candidates`` land on a clean surface of
    j within the loose gate; ``inliers`` of them agree within ``inlier_sigmas``."""

    candidates: int
    inliers: int
    points: PairPoints | None  # the gated points (None when too few)
    scale: float  # robust spread of the candidates' whitened residuals


def associate_pair(
    src: SourcePoints,
    T_j_i: FloatArray,
    depth_j: FloatArray,
    K_j: FloatArray,
    radius: int,
    noise: NoiseOptions,
    gate_m: float,
    gate_sigmas: float,
    inlier_sigmas: float,
    max_points: int,
    min_points: int,
    cache: PlaneCache | None = None,
    max_candidates: int | None = None,
) -> PairCheck:
    """Project i's points into j at ``T_j_i`` and keep those on j's clean surfaces (``cache``:
    j's plane fits kept between calls; ``max_candidates``: look at no more than this many of
    the points that land inside j, in the sources' order, which spans the image and the frames)."""
    _, H, W = depth_j.shape
    p = src.X @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    front = p[:, 2] > 0.05
    uv = project(K_j, np.where(front[:, None], p, 1.0))
    inside = front & (uv[:, 0] > radius) & (uv[:, 0] < W - 1 - radius)
    inside &= (uv[:, 1] > radius) & (uv[:, 1] < H - 1 - radius)
    idx = np.flatnonzero(inside)
    if max_candidates is not None:
        idx = idx[:max_candidates]
    if len(idx) < min_points:
        return PairCheck(candidates=0, inliers=0, points=None, scale=float("nan"))
    centre = np.round(uv[idx]).astype(np.int64)
    fit = (
        cache.fit(src.frame[idx], centre)
        if cache is not None
        else fit_planes(depth_j, src.frame[idx], centre, radius)
    )
    clean = clean_surface(fit, float(K_j[0, 0]), noise)
    z0 = fit.a + np.einsum("nk,nk->n", fit.slope, uv[idx] - centre)
    raw = p[idx, 2] - z0
    sigma = np.sqrt(src.sigma[idx] ** 2 + noise.depth_sigma(np.abs(z0)) ** 2)
    r_w = np.abs(raw) / sigma
    cand = clean & (np.abs(raw) < gate_m)
    n_cand = int(cand.sum())
    n_in = int((cand & (r_w < inlier_sigmas)).sum())
    if n_cand < min_points:
        return PairCheck(candidates=n_cand, inliers=n_in, points=None, scale=float("nan"))
    scale = max(1.0, 1.4826 * float(np.median(r_w[cand])))
    ok = np.flatnonzero(cand & (r_w < max(gate_sigmas, 3.0 * scale)))[:max_points]
    if len(ok) < min_points:
        return PairCheck(candidates=n_cand, inliers=n_in, points=None, scale=scale)
    sel = idx[ok]
    pts = PairPoints(
        X=src.X[sel],
        uv0=uv[sel],
        z0=z0[ok],
        grad=fit.slope[ok],
        inv_sigma=1.0 / sigma[ok],
        raw_m=raw[ok],
        index=sel,
    )
    return PairCheck(candidates=n_cand, inliers=n_in, points=pts, scale=scale)


@dataclass(frozen=True)
class StepTerm:
    """One ordered pair's points in a one-camera Gauss-Newton step: the moving camera is the
    pair's source (``moving_source``) or its target."""

    points: PairPoints
    K_j: FloatArray
    T_ref_i: FloatArray
    T_ref_j: FloatArray
    moving_source: bool
    scale: float  # the Huber threshold's scale (robust spread of the pair, >= 1)


NormalEquations = tuple[FloatArray, FloatArray, FloatArray, FloatArray]


def pair_normal_equations(term: StepTerm, huber_k: float) -> NormalEquations:
    """A pair's robust Gauss-Newton normal equations ``(H_source, g_source, H_target, g_target)``
    for moving its source or its target alone (``moving_source`` is ignored here)."""
    p = term.points
    m = PlaneMeasurement(
        X=p.X,
        source=np.zeros(len(p.X), dtype=np.int64),
        uv0=p.uv0,
        z0=p.z0,
        grad=p.grad,
        inv_sigma=p.inv_sigma,
        K_j=term.K_j,
    )
    Ti, Tj = term.T_ref_i, term.T_ref_j
    r, J_s, J_t = plane_residual([(Ti[:3, :3], Ti[:3, 3])], (Tj[:3, :3], Tj[:3, 3]), m, True)
    assert J_s is not None and J_t is not None
    w = np.minimum(1.0, huber_k * max(term.scale, 1.0) / np.maximum(np.abs(r), 1e-12))
    wr = w * r
    return (J_s * w[:, None]).T @ J_s, J_s.T @ wr, (J_t * w[:, None]).T @ J_t, J_t.T @ wr


def solve_step(H: FloatArray, g: FloatArray) -> tuple[FloatArray, float]:
    """``delta = -H^-1 g`` and its chi-square ``delta^T H delta`` (zero without information)."""
    if not np.any(H):
        return np.zeros(6), 0.0
    delta = np.asarray(-np.linalg.solve(H + 1e-9 * np.eye(6), g), dtype=np.float64)
    return delta, float(delta @ H @ delta)


def pose_step(terms: list[StepTerm], huber_k: float) -> tuple[FloatArray, FloatArray, float]:
    """One robust Gauss-Newton step for one camera against fixed others, over the plane
    residuals of ``terms``: ``(delta (6, [rot, trans], right perturbation), H (6x6), chi2)`` with
    ``chi2 = delta^T H delta``. ``delta`` is zero and ``H`` zero without points."""
    H = np.zeros((6, 6))
    g = np.zeros(6)
    for term in terms:
        H_s, g_s, H_t, g_t = pair_normal_equations(term, huber_k)
        H += H_s if term.moving_source else H_t
        g += g_s if term.moving_source else g_t
    delta, chi2 = solve_step(H, g)
    return delta, H, chi2


@dataclass(frozen=True)
class Registration:
    """A pair's relative pose from depth alone (point-to-plane ICP over local planes)."""

    T_j_i: FloatArray  # maps points of i into j
    share: float  # inliers / candidates at the result
    candidates: int
    H: FloatArray  # (6, 6) information of T_j_i (right perturbation, [rot, trans])
    iterations: int


# (loose gate in metres, iterations): wide first, to pull in from a rough start
ICP_SCHEDULE: tuple[tuple[float, int], ...] = ((0.30, 8), (0.10, 6), (0.04, 6))


def register_pair(
    src: SourcePoints,
    depth_j: FloatArray,
    K_j: FloatArray,
    T_j_i: FloatArray,
    noise: NoiseOptions,
    radius: int = 3,
    schedule: tuple[tuple[float, int], ...] = ICP_SCHEDULE,
    min_points: int = 30,
) -> Registration | None:
    """Refine ``T_j_i`` so that i's points lie on j's depth (robust Gauss-Newton on the plane
    residual, re-associating every iteration, the gate narrowing as in ``schedule``). None when
    the pair loses its overlap on the way."""
    T = np.asarray(T_j_i, dtype=np.float64)
    eye = np.eye(4)
    iterations = 0
    chk: PairCheck | None = None
    H = np.zeros((6, 6))
    for gate_m, n_it in schedule:
        for _ in range(n_it):
            chk = associate_pair(src, T, depth_j, K_j, radius, noise, gate_m, 4.0, 3.0, 2000, min_points)
            if chk.points is None:
                return None
            delta, H, _chi2 = pose_step([StepTerm(chk.points, K_j, T, eye, True, chk.scale)], noise.huber_k)
            T = matrix_from_pose(pose_from_matrix(T).compose(gtsam.Pose3.Expmap(delta)))
            iterations += 1
            if np.linalg.norm(delta[:3]) < 1e-5 and np.linalg.norm(delta[3:]) < 1e-5:
                break
    final = associate_pair(src, T, depth_j, K_j, radius, noise, schedule[-1][0], 4.0, 3.0, 2000, min_points)
    if final.points is None or final.candidates == 0:
        return None
    return Registration(
        T_j_i=T,
        share=final.inliers / final.candidates,
        candidates=final.candidates,
        H=H,
        iterations=iterations,
    )
