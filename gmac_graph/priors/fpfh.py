"""Global registration of two depth maps from their geometry alone: FPFH descriptors (Rusu et al.
2009, as Open3D computes them) on a voxel-downsampled cloud, mutual nearest-neighbour matches,
then RANSAC over three-point samples with an edge-length check, as Open3D's
``registration_ransac_based_on_feature_matching`` does. Written in numpy (a few thousand points:
brute-force neighbours are cheaper than building a tree), so the default prior needs no optional
package; :mod:`benchmarks.priors` runs Open3D's own pipeline beside it as the peer.

Convention: hypotheses are ``T_j_i`` (points of camera i into camera j).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gmac_graph.priors.views import View

FloatArray = NDArray[np.float64]

_BINS = 11


@dataclass(frozen=True)
class FpfhFeatures:
    X: FloatArray  # (N, 3) downsampled points, camera axes
    n: FloatArray  # (N, 3) their normals
    F: FloatArray  # (N, 33) FPFH descriptors
    voxel: float


def _voxel_indices(X: FloatArray, voxel: float) -> NDArray[np.int64]:
    """The first point in every occupied voxel (a 1-D key: far cheaper than unique rows)."""
    cell = np.floor(X / voxel).astype(np.int64)
    cell -= cell.min(axis=0)
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def _pair_features(p1: FloatArray, n1: FloatArray, p2: FloatArray, n2: FloatArray) -> FloatArray:
    """Open3D's ``ComputePairFeatures``: (f1 angle about the normal, f2, f3, distance) per row."""
    dp = p2 - p1
    f4 = np.linalg.norm(dp, axis=1)
    safe = np.maximum(f4, 1e-12)
    a1 = np.einsum("nk,nk->n", n1, dp) / safe
    a2 = np.einsum("nk,nk->n", n2, dp) / safe
    swap = np.arccos(np.clip(np.abs(a1), 0, 1)) > np.arccos(np.clip(np.abs(a2), 0, 1))
    s1 = np.where(swap[:, None], n2, n1)
    s2 = np.where(swap[:, None], n1, n2)
    d = np.where(swap[:, None], -dp, dp)
    f3 = np.where(swap, -a2, a1)
    v = np.cross(d, s1)
    vn = np.linalg.norm(v, axis=1)
    v = v / np.maximum(vn, 1e-12)[:, None]
    w = np.cross(s1, v)
    f2 = np.einsum("nk,nk->n", v, s2)
    f1 = np.arctan2(np.einsum("nk,nk->n", w, s2), np.einsum("nk,nk->n", s1, s2))
    return np.stack([f1, f2, f3, f4], axis=1)


def fpfh_features(
    view: View, rng: np.random.Generator, voxel: float = 0.05, max_points: int = 1500
) -> FpfhFeatures:
    """FPFH (33 bins) of ``view``'s clean points downsampled to ``voxel`` metres, feature radius
    five voxels."""
    clean = view.clean  # every second pixel
    X = view.P[::2, ::2][: clean.shape[0], : clean.shape[1]][clean]
    nrm = view.N[clean]
    if len(X) == 0:
        return FpfhFeatures(X=np.zeros((0, 3)), n=np.zeros((0, 3)), F=np.zeros((0, 3 * _BINS)), voxel=voxel)
    keep = _voxel_indices(X, voxel)
    if len(keep) > max_points:
        keep = np.sort(rng.choice(keep, size=max_points, replace=False))
    X, nrm = X[keep], nrm[keep]
    N = len(X)
    radius = 5.0 * voxel
    d2 = np.sum(X**2, 1)[:, None] + np.sum(X**2, 1)[None, :] - 2.0 * X @ X.T
    nb = (d2 < radius**2) & ~np.eye(N, dtype=bool)
    a, b = np.nonzero(nb)
    spfh = np.zeros((N, 3 * _BINS))
    if len(a):
        f = _pair_features(X[a], nrm[a], X[b], nrm[b])
        i1 = np.clip(((f[:, 0] + np.pi) / (2 * np.pi) * _BINS).astype(np.int64), 0, _BINS - 1)
        i2 = np.clip(((f[:, 1] + 1.0) * 0.5 * _BINS).astype(np.int64), 0, _BINS - 1)
        i3 = np.clip(((f[:, 2] + 1.0) * 0.5 * _BINS).astype(np.int64), 0, _BINS - 1)
        for k, idx in enumerate((i1, i2, i3)):
            flat = np.bincount(a * (3 * _BINS) + k * _BINS + idx, minlength=N * 3 * _BINS)
            spfh += flat.reshape(N, 3 * _BINS)
        cnt = np.bincount(a, minlength=N).astype(np.float64)
        spfh *= (100.0 / np.maximum(cnt, 1.0))[:, None]
        # FPFH: own histogram plus the neighbours', weighted by inverse distance
        w = np.zeros((N, N))
        w[a, b] = 1.0 / np.sqrt(np.maximum(d2[a, b], 1e-12))
        ws = w.sum(1)
        F = spfh + (w @ spfh) / np.maximum(ws, 1e-12)[:, None]
    else:
        F = spfh
    return FpfhFeatures(X=X, n=nrm, F=F, voxel=voxel)


def _kabsch_batch(A: FloatArray, B: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rigid ``(R (S,3,3), t (S,3))`` taking point triples A (S, 3, 3) onto B (S, 3, 3)."""
    ca = A.mean(1)
    cb = B.mean(1)
    Hm = np.einsum("ska,skb->sab", A - ca[:, None], B - cb[:, None])
    U, _, Vt = np.linalg.svd(Hm)
    det = np.linalg.det(np.einsum("sba,scb->sac", Vt, U))
    D = np.repeat(np.eye(3)[None], len(A), axis=0)
    D[:, 2, 2] = np.sign(det)
    R = np.einsum("sba,sbc,sdc->sad", Vt, D, U)
    t = cb - np.einsum("sab,sb->sa", R, ca)
    return R, t


def fpfh_hypotheses(
    fi: FpfhFeatures,
    fj: FpfhFeatures,
    rng: np.random.Generator,
    iterations: int = 3000,
    keep: int = 3,
    edge_ratio: float = 0.9,
) -> list[FloatArray]:
    """The ``keep`` best (most inliers, distinct) ``T_j_i`` of a feature-matching RANSAC."""
    if len(fi.X) < 10 or len(fj.X) < 10:
        return []
    d2 = np.sum(fi.F**2, 1)[:, None] + np.sum(fj.F**2, 1)[None, :] - 2.0 * fi.F @ fj.F.T
    fwd = np.argmin(d2, axis=1)
    bwd = np.argmin(d2, axis=0)
    src = np.flatnonzero(bwd[fwd] == np.arange(len(fi.X)))
    dst = fwd[src]
    M = len(src)
    if M < 6:
        return []
    P, Q = fi.X[src], fj.X[dst]
    s = rng.integers(0, M, size=(iterations, 3))
    ok = (s[:, 0] != s[:, 1]) & (s[:, 1] != s[:, 2]) & (s[:, 0] != s[:, 2])
    s = s[ok]
    A, B = P[s], Q[s]
    la = np.linalg.norm(A[:, [0, 1, 2]] - A[:, [1, 2, 0]], axis=2)
    lb = np.linalg.norm(B[:, [0, 1, 2]] - B[:, [1, 2, 0]], axis=2)
    ratio = np.minimum(la, lb) / np.maximum(np.maximum(la, lb), 1e-12)
    good = np.all(ratio > edge_ratio, axis=1) & np.all(la > 2.0 * fi.voxel, axis=1)
    A, B = A[good], B[good]
    if not len(A):
        return []
    R, t = _kabsch_batch(A, B)
    pred = np.einsum("sab,mb->sma", R, P) + t[:, None, :]
    inl = np.linalg.norm(pred - Q[None], axis=2) < 1.5 * fi.voxel
    cnt = inl.sum(1)
    out: list[FloatArray] = []
    for k in np.argsort(-cnt):
        if len(out) >= keep or cnt[k] < 6:
            break
        m = inl[k]
        Rk, tk = _kabsch_batch(P[m][None], Q[m][None]) if m.sum() >= 3 else (R[k : k + 1], t[k : k + 1])
        T = np.eye(4)
        T[:3, :3] = Rk[0]
        T[:3, 3] = tk[0]
        if any(
            np.linalg.norm(T[:3, 3] - U[:3, 3]) < 0.1 and np.trace(T[:3, :3].T @ U[:3, :3]) > 2.99
            for U in out
        ):
            continue
        out.append(T)
    return out
