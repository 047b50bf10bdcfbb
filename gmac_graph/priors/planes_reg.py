"""Pair hypotheses from planes, for rooms and other plane-dominated scenes.

* :func:`extract_planes` -- the largest planes of one camera's depth (1-point RANSAC on points
  with normals, a least-squares refit, removal, repeat).
* :func:`plane_triplet_hypotheses` -- three non-parallel planes seen by both cameras fix a
  relative pose: the rotation from the normals (Kabsch), the translation from the three plane
  offsets. Every assignment whose pairwise normal angles agree is one hypothesis; plain, textureless
  geometry (a cabinet on a floor) is enough.
* :func:`rectified_plane_hypotheses` -- each large plane resampled as an orthographic, metric
  image (a top-down view of a floor, a frontal view of a wall), where a change of viewpoint is only
  an in-plane rotation and shift. SIFT matches between two such views with a 2-D rigid RANSAC give
  a pose that ordinary image features, distorted by 60 deg of perspective change, do not.

Plane convention: ``n . X + d = 0`` in camera axes with the unit normal ``n`` facing the camera
(``d > 0``). A pose ``T_j_i`` maps plane ``(n_i, d_i)`` to ``(R n_i, d_i - (R n_i) . t)``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.priors.views import View

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Plane:
    n: FloatArray  # (3,) unit normal facing the camera
    d: float  # n . X + d = 0
    count: int  # inlier pixels of the subsampled grid
    centroid: FloatArray  # (3,)
    inliers: FloatArray  # (M, 3) inlier points (subsampled grid)


@dataclass
class RectifiedPlane:
    """An orthographic image of one plane: pixel (c, r) is the plane point
    ``origin + (a0 + c s) e1 + (b0 + r s) e2``."""

    plane: Plane
    e1: FloatArray
    e2: FloatArray
    origin: FloatArray
    a0: float
    b0: float
    s: float
    kp_ab: FloatArray  # (M, 2) keypoints in plane coordinates (metres)
    des: NDArray[Any] | None


def extract_planes(
    view: View,
    rng: np.random.Generator,
    max_planes: int = 6,
    stride: int = 3,
    min_share: float = 0.03,
    seeds: int = 80,
) -> list[Plane]:
    """The largest planes of ``view``'s depth (see the module docstring)."""
    # ``clean`` and ``N`` are on every second pixel already
    clean = view.clean[::stride, ::stride]
    X = view.P[:: 2 * stride, :: 2 * stride][: clean.shape[0], : clean.shape[1]][clean]
    nrm = view.N[::stride, ::stride][clean]
    X32, n32 = X.astype(np.float32), nrm.astype(np.float32)
    total = len(X)
    planes: list[Plane] = []
    if total < 50:
        return planes
    alive = np.ones(total, dtype=bool)
    tol_rel = 0.012
    for _ in range(max_planes):
        idx = np.flatnonzero(alive)
        if len(idx) < min_share * total:
            break
        Xa, na = X[idx], nrm[idx]
        seed = rng.choice(len(idx), size=min(seeds, len(idx)), replace=False)
        n_s = n32[idx][seed]
        d_s = -np.einsum("sk,sk->s", n_s, X32[idx][seed])
        dist = np.abs(X32[idx] @ n_s.T + d_s[None, :])  # (M, S)
        tol = (0.01 + tol_rel * X32[idx][:, 2])[:, None]
        inl = (dist < tol) & ((n32[idx] @ n_s.T) > 0.93)
        best = int(np.argmax(inl.sum(axis=0)))
        mask = inl[:, best]
        need = max(min_share * total, 10)
        if mask.sum() < need:
            break
        # least-squares refit, then the inliers once more
        for _ in range(2):
            if mask.sum() < need:
                break
            P = Xa[mask]
            c = P.mean(axis=0)
            _, _, Vt = np.linalg.svd(P - c, full_matrices=False)
            n = Vt[2]
            if n @ c > 0:
                n = -n
            d = -float(n @ c)
            mask = (np.abs(Xa @ n + d) < 0.01 + tol_rel * Xa[:, 2]) & ((na @ n) > 0.9)
        if mask.sum() < need:
            alive[idx[inl[:, best]]] = False
            continue
        P = Xa[mask]
        planes.append(Plane(n=n, d=d, count=int(mask.sum()), centroid=P.mean(axis=0), inliers=P))
        alive[idx[mask]] = False
    return planes


def _kabsch(A: FloatArray, B: FloatArray) -> FloatArray:
    """Rotation R minimizing sum |R a_k - b_k|^2 over rows of A, B (k, 3)."""
    Hm = A.T @ B
    U, _, Vt = np.linalg.svd(Hm)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R: FloatArray = Vt.T @ D @ U.T
    return R


def plane_triplet_hypotheses(
    pi: list[Plane], pj: list[Plane], max_angle_diff_deg: float = 8.0, min_span: float = 0.25
) -> list[FloatArray]:
    """``T_j_i`` from every assignment of three non-parallel planes of i to three of j whose
    pairwise normal angles agree within ``max_angle_diff_deg``."""
    out: list[FloatArray] = []
    if len(pi) < 3 or len(pj) < 3:
        return out
    Ni = np.stack([p.n for p in pi])
    Nj = np.stack([p.n for p in pj])
    di = np.array([p.d for p in pi])
    dj = np.array([p.d for p in pj])
    Ai = np.degrees(np.arccos(np.clip(Ni @ Ni.T, -1, 1)))
    Aj = np.degrees(np.arccos(np.clip(Nj @ Nj.T, -1, 1)))
    for tri in itertools.combinations(range(len(pi)), 3):
        a, b, c = tri
        if abs(np.linalg.det(Ni[list(tri)])) < min_span:
            continue
        for perm in itertools.permutations(range(len(pj)), 3):
            x, y, z = perm
            if (
                abs(Ai[a, b] - Aj[x, y]) > max_angle_diff_deg
                or abs(Ai[a, c] - Aj[x, z]) > max_angle_diff_deg
                or abs(Ai[b, c] - Aj[y, z]) > max_angle_diff_deg
            ):
                continue
            R = _kabsch(Ni[list(tri)], Nj[list(perm)])
            A = Nj[list(perm)]
            if abs(np.linalg.det(A)) < min_span:
                continue
            t = np.linalg.solve(A, di[list(tri)] - dj[list(perm)])
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = t
            out.append(T)
    return out


def plane_pair_hypotheses(
    vi: View,
    vj: View,
    pi: list[Plane],
    pj: list[Plane],
    score: Any,
    max_angle_diff_deg: float = 8.0,
    min_angle_deg: float = 25.0,
    search_m: float = 1.2,
    step_m: float = 0.05,
    keep: int = 2,
) -> list[FloatArray]:
    """``T_j_i`` from two non-parallel planes matched between i and j (a floor and one face of a
    cabinet): they fix the rotation and two of the three translation directions; the third, along
    the planes' common line, is searched over ``+-search_m`` around where the planes' centroids
    put it, each offset scored by ``score(T_j_i (M, 4, 4)) -> (M,)``; the ``keep`` best offsets
    of every assignment are returned."""
    out: list[FloatArray] = []
    if len(pi) < 2 or len(pj) < 2:
        return out
    Ni = np.stack([p.n for p in pi])
    Nj = np.stack([p.n for p in pj])
    Ai = np.degrees(np.arccos(np.clip(Ni @ Ni.T, -1, 1)))
    Aj = np.degrees(np.arccos(np.clip(Nj @ Nj.T, -1, 1)))
    lam = np.arange(-search_m, search_m + 1e-9, step_m)
    cands: list[FloatArray] = []
    for a, b in itertools.combinations(range(len(pi)), 2):
        if not (min_angle_deg < Ai[a, b] < 180.0 - min_angle_deg):
            continue
        for x, y in itertools.permutations(range(len(pj)), 2):
            if abs(Ai[a, b] - Aj[x, y]) > max_angle_diff_deg:
                continue
            ua = np.cross(Ni[a], Ni[b])
            ux = np.cross(Nj[x], Nj[y])
            A3 = np.stack([Ni[a], Ni[b], ua / np.linalg.norm(ua)])
            B3 = np.stack([Nj[x], Nj[y], ux / np.linalg.norm(ux)])
            R = _kabsch(A3, B3)
            u = B3[2]
            # least-norm translation for the two planes, then the free direction u
            A2 = np.stack([Nj[x], Nj[y]])
            rhs = np.array([pi[a].d - pj[x].d, pi[b].d - pj[y].d])
            t0 = A2.T @ np.linalg.solve(A2 @ A2.T, rhs)
            # where the planes' visible parts line up along u (a start, not an answer)
            c_i = 0.5 * (pi[a].centroid + pi[b].centroid)
            c_j = 0.5 * (pj[x].centroid + pj[y].centroid)
            lam0 = float(u @ (c_j - R @ c_i - t0))
            T = np.repeat(np.eye(4)[None], len(lam), axis=0)
            T[:, :3, :3] = R
            T[:, :3, 3] = t0 + (lam0 + lam)[:, None] * u
            cands.append(T)
    for T in cands:
        s = score(T)
        for k in np.argsort(-s)[:keep]:
            if s[k] > 0:
                out.append(T[k])
    return out


def _plane_basis(n: FloatArray) -> tuple[FloatArray, FloatArray]:
    """An in-plane orthonormal pair with ``e1 x e2 = n`` (right-handed with the normal)."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(ref, n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return e1, e2


def rectify_plane(
    view: View, plane: Plane, sift: Any, max_side: int = 400, min_res_m: float = 0.004
) -> RectifiedPlane | None:
    """``plane`` of ``view`` as an orthographic metric image with SIFT keypoints, or None when it
    is too small or the view has no image."""
    if view.gray is None:
        return None
    e1, e2 = _plane_basis(plane.n)
    o = plane.centroid
    ab = (plane.inliers - o) @ np.stack([e1, e2], axis=1)
    lo = np.percentile(ab, 1, axis=0)
    hi = np.percentile(ab, 99, axis=0)
    ext = hi - lo
    if ext.min() < 0.2:
        return None
    # about the image's own sampling at the plane's median depth
    z_med = float(np.median(plane.inliers[:, 2]))
    s = max(min_res_m, z_med / float(view.K[0, 0]) * 1.2, float(ext.max()) / max_side)
    Wr = int(ext[0] / s) + 1
    Hr = int(ext[1] / s) + 1
    cc, rr = np.meshgrid(np.arange(Wr, dtype=np.float64), np.arange(Hr, dtype=np.float64))
    a = lo[0] + cc * s
    b = lo[1] + rr * s
    X = o[None, None, :] + a[..., None] * e1 + b[..., None] * e2
    K = view.K
    z = X[..., 2]
    front = z > 0.05
    zs = np.where(front, z, 1.0)
    mu = (K[0, 0] * X[..., 0] / zs + K[0, 1] * X[..., 1] / zs + K[0, 2]).astype(np.float32)
    mv = (K[1, 1] * X[..., 1] / zs + K[1, 2]).astype(np.float32)
    img = cv2.remap(view.gray, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    dep = cv2.remap(view.depth.astype(np.float32), mu, mv, cv2.INTER_NEAREST, borderValue=0)
    on = front & (dep > 0) & (np.abs(dep - z) < 0.02 + 0.015 * z)
    mask = cv2.erode(on.astype(np.uint8) * 255, np.ones((5, 5), np.uint8))
    if int(mask.sum() / 255) < 2000:
        return None
    img = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(img)
    kp, des = sift.detectAndCompute(img, mask)
    pts = np.array([k.pt for k in kp], dtype=np.float64).reshape(-1, 2)
    kp_ab = np.stack([lo[0] + pts[:, 0] * s, lo[1] + pts[:, 1] * s], axis=1)
    return RectifiedPlane(
        plane=plane, e1=e1, e2=e2, origin=o, a0=float(lo[0]), b0=float(lo[1]), s=s, kp_ab=kp_ab, des=des
    )


def _rigid2d_ransac(
    A: FloatArray, B: FloatArray, tol: float, iters: int, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray, int] | None:
    """2-D rotation R and shift t with ``B ~ R A + t`` from matches (M, 2), by 2-point RANSAC."""
    m = len(A)
    if m < 3:
        return None
    i0 = rng.integers(0, m, iters)
    i1 = rng.integers(0, m, iters)
    keep = i0 != i1
    i0, i1 = i0[keep], i1[keep]
    va = A[i1] - A[i0]
    vb = B[i1] - B[i0]
    la = np.linalg.norm(va, axis=1)
    lb = np.linalg.norm(vb, axis=1)
    keep = (la > 0.05) & (np.abs(la - lb) < 2 * tol)
    i0, va, vb = i0[keep], va[keep], vb[keep]
    if not len(i0):
        return None
    ang = np.arctan2(vb[:, 1], vb[:, 0]) - np.arctan2(va[:, 1], va[:, 0])
    c, s = np.cos(ang), np.sin(ang)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (S, 2, 2)
    t = B[i0] - np.einsum("sab,sb->sa", R, A[i0])
    pred = np.einsum("sab,mb->sma", R, A) + t[:, None, :]
    inl = np.linalg.norm(pred - B[None], axis=2) < tol
    cnt = inl.sum(axis=1)
    k = int(np.argmax(cnt))
    mask = inl[k]
    if mask.sum() < 3:
        return None
    # least squares on the inliers (2-D Kabsch)
    a, b = A[mask], B[mask]
    ca, cb = a.mean(0), b.mean(0)
    Hm = (a - ca).T @ (b - cb)
    th = np.arctan2(Hm[0, 1] - Hm[1, 0], Hm[0, 0] + Hm[1, 1])
    Rf = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    tf = cb - Rf @ ca
    return Rf, tf, int(mask.sum())


def rectified_plane_hypotheses(
    ri: list[RectifiedPlane],
    rj: list[RectifiedPlane],
    rng: np.random.Generator,
    ratio: float = 0.85,
    min_inliers: int = 8,
    max_normal_angle_deg: float | None = None,
) -> list[tuple[FloatArray, int]]:
    """``(T_j_i, inliers)`` from SIFT matches between every rectified plane of i and of j."""
    out: list[tuple[FloatArray, int]] = []
    bf = cv2.BFMatcher(cv2.NORM_L2)
    for a in ri:
        for b in rj:
            if a.des is None or b.des is None or len(a.des) < 3 or len(b.des) < 3:
                continue
            pairs = [
                m[0]
                for m in bf.knnMatch(a.des, b.des, k=2)
                if len(m) == 2 and m[0].distance < ratio * m[1].distance
            ]
            if len(pairs) < min_inliers:
                continue
            A = a.kp_ab[[m.queryIdx for m in pairs]]
            B = b.kp_ab[[m.trainIdx for m in pairs]]
            tol = 2.5 * max(a.s, b.s) + 0.01
            fit = _rigid2d_ransac(A, B, tol, 400, rng)
            if fit is None or fit[2] < min_inliers:
                continue
            R2, t2, n_inl = fit
            Fi = np.stack([a.e1, a.e2, a.plane.n], axis=1)
            Fj = np.stack([b.e1, b.e2, b.plane.n], axis=1)
            M = np.eye(3)
            M[:2, :2] = R2
            R = Fj @ M @ Fi.T
            t = b.origin + Fj @ np.array([t2[0], t2[1], 0.0]) - R @ a.origin
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = t
            out.append((T, n_inl))
    return out
