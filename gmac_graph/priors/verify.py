"""One test for every pair hypothesis, whatever its source: a short refinement on depth, then
agreement of depth and of band-passed images at the refined pose, in both directions.

* :func:`refine` -- point-to-plane ICP with projective association (i's sampled points into j's
  depth map) and a narrowing gate: a few milliseconds for a pair, enough to pull a hypothesis
  that is a few degrees / centimetres off onto the surfaces it explains.
* :func:`agreement` -- of i's points that j sees (inside j's image, valid depth there): the share
  whose depth agrees, the share that would lie in j's free space (in front of what j measured:
  a contradiction, not an occlusion), and the normalized cross-correlation of the band-passed
  images at the agreeing points. Wrong poses on planar or repetitive geometry can make depth agree;
  they rarely make texture correlate, and never both directions at once.
* :func:`coarse_scores` -- the depth share of many hypotheses at once (no refinement), to rank a
  source's candidates before the few best are refined.
* :func:`verify_pair` -- refinement plus both directions' agreement, with a verdict and its reason.

Convention: ``T_j_i`` maps points of camera i into camera j (``p_j = R X_i + t``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import invert, so3_exp
from gmac_graph.priors.views import View

FloatArray = NDArray[np.float64]

# (gate in metres, iterations): from a hypothesis a few degrees / centimetres off
REFINE_SCHEDULE: tuple[tuple[float, int], ...] = ((0.20, 5), (0.08, 4), (0.03, 4))


@dataclass(frozen=True)
class VerifyOptions:
    min_seen: int = 60  # points of one camera the other must see for a pair to be judged
    min_share: float = 0.55  # depth agreement (both directions) a verified pair needs
    max_violation: float = 0.06  # free-space violations tolerated (share of the seen points)
    min_ncc: float = 0.25  # band-passed image correlation at the agreeing points
    tol_m: float = 0.015  # depth agreement tolerance: tol_m + tol_rel * z
    tol_rel: float = 0.012


@dataclass(frozen=True)
class Agreement:
    """How camera i's points fit camera j's depth and image at one pose."""

    seen: int
    agree: int
    violate: int
    ncc: float

    @property
    def share(self) -> float:
        return self.agree / self.seen if self.seen else 0.0

    @property
    def violation(self) -> float:
        return self.violate / self.seen if self.seen else 1.0


@dataclass(frozen=True)
class Verdict:
    """A refined hypothesis, its agreement both ways and whether it passed (``reason`` says why
    not). ``score`` orders hypotheses of one pair."""

    T_j_i: FloatArray
    ij: Agreement
    ji: Agreement
    ok: bool
    reason: str
    H: FloatArray  # (6, 6) Gauss-Newton information of T_j_i (left perturbation, [rot, trans])

    @property
    def share(self) -> float:
        return min(self.ij.share, self.ji.share)

    @property
    def ncc(self) -> float:
        return min(self.ij.ncc, self.ji.ncc)

    @property
    def score(self) -> float:
        return _score(self.ij, self.ji)


def _score(ij: Agreement, ji: Agreement) -> float:
    """Depth agreement plus image correlation (the weaker direction of each), less twice the
    free-space violations."""
    return min(ij.share, ji.share) + min(ij.ncc, ji.ncc) - 2.0 * max(ij.violation, ji.violation)


def _tol(z: FloatArray, opt: VerifyOptions) -> FloatArray:
    return opt.tol_m + opt.tol_rel * z


def _lookup(view: View, p: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """Nearest pixel (row, col) of points ``p`` (N, 3) in ``view`` and whether it is inside and
    in front."""
    H, W = view.shape
    K = view.K
    z = p[:, 2]
    front = z > 0.05
    zs = np.where(front, z, 1.0)
    u = np.rint(K[0, 0] * p[:, 0] / zs + K[0, 1] * p[:, 1] / zs + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * p[:, 1] / zs + K[1, 2]).astype(np.int64)
    inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return np.where(inside, v, 0), np.where(inside, u, 0), inside


def agreement(src: View, dst: View, T_j_i: FloatArray, opt: VerifyOptions) -> Agreement:
    """Of ``src``'s sampled points moved into ``dst`` by ``T_j_i``: those ``dst`` sees, agrees
    with, contradicts; NCC of the band-passed images at the agreeing ones (0 without images)."""
    p = src.X @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    r, c, inside = _lookup(dst, p)
    z_j = dst.depth[r, c]
    dz = z_j - p[:, 2]
    tol = _tol(p[:, 2], opt)
    # a point behind what j measured is hidden from j: it neither agrees nor contradicts
    seen = inside & (z_j > 0) & (dz > -2.0 * tol)
    agree = seen & (np.abs(dz) < tol)
    # agreeing normals too: a point on a wall must not land on a floor at the same depth
    n_rot = src.n @ T_j_i[:3, :3].T
    agree &= np.einsum("nk,nk->n", n_rot, dst.N[r // 2, c // 2]) > 0.5
    violate = seen & (dz > 2.0 * tol)
    ncc = 0.0
    n_agree = int(agree.sum())
    if src.band is not None and dst.band is not None and n_agree >= 20:
        a = src.band[src.uv[agree, 1], src.uv[agree, 0]]
        b = dst.band[r[agree], c[agree]]
        a = a - a.mean()
        b = b - b.mean()
        den = float(np.sqrt((a @ a) * (b @ b)))
        ncc = float(a @ b) / den if den > 1e-9 else 0.0
    return Agreement(seen=int(seen.sum()), agree=n_agree, violate=int(violate.sum()), ncc=ncc)


def coarse_scores(
    src: View, dst: View, T_j_i: FloatArray, opt: VerifyOptions, n_max: int = 300
) -> FloatArray:
    """A quick score for many hypotheses ``T_j_i`` (M, 4, 4) at once, on the first ``n_max``
    sampled points, with a loose tolerance (the hypotheses are not refined): the share of seen
    points whose depth and normal agree, minus twice the share of free-space violations, plus
    half the band-passed image correlation at the agreeing points. (M,), -1 where fewer than
    ``opt.min_seen / 3`` points are seen."""
    X = src.X[:n_max]
    Rt = np.ascontiguousarray(T_j_i[:, :3, :3].transpose(0, 2, 1))
    p = np.matmul(X[None], Rt) + T_j_i[:, None, :3, 3]
    H, W = dst.shape
    K = dst.K
    z = p[..., 2]
    front = z > 0.05
    zs = np.where(front, z, 1.0)
    u = np.rint(K[0, 0] * p[..., 0] / zs + K[0, 1] * p[..., 1] / zs + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * p[..., 1] / zs + K[1, 2]).astype(np.int64)
    inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    r = np.where(inside, v, 0)
    c = np.where(inside, u, 0)
    z_j = dst.depth[r, c]
    dz = z_j - z
    tol = 3.0 * _tol(z, opt)
    seen = inside & (z_j > 0) & (dz > -2.0 * tol)
    n_rot = np.matmul(src.n[:n_max][None], Rt)
    agree = seen & (np.abs(dz) < tol) & ((n_rot * dst.N[r // 2, c // 2]).sum(axis=2) > 0.5)
    n_seen = seen.sum(axis=1)
    n_agree = agree.sum(axis=1)
    violate = (seen & (dz > 2.0 * tol)).sum(axis=1)
    out = (n_agree - 2.0 * violate) / np.maximum(n_seen, 1)
    if src.band is not None and dst.band is not None:
        a = src.band[src.uv[:n_max, 1], src.uv[:n_max, 0]][None, :]
        b = dst.band[r, c]
        w = agree.astype(np.float64)
        cnt = np.maximum(n_agree, 1)
        ma = (w * a).sum(1) / cnt
        mb = (w * b).sum(1) / cnt
        da = (a - ma[:, None]) * w
        db = (b - mb[:, None]) * w
        den = np.sqrt((da * da).sum(1) * (db * db).sum(1))
        ncc = np.where((den > 1e-9) & (n_agree >= 10), (da * db).sum(1) / np.maximum(den, 1e-9), 0.0)
        out = out + 0.5 * ncc
    out = np.where(n_seen >= max(opt.min_seen // 3, 10), out, -1.0)
    return np.asarray(out, dtype=np.float64)


def refine(
    src: View,
    dst: View,
    T_j_i: FloatArray,
    schedule: tuple[tuple[float, int], ...] = REFINE_SCHEDULE,
) -> tuple[FloatArray, FloatArray, int]:
    """Point-to-plane ICP of ``src``'s points onto ``dst``'s surfaces from ``T_j_i``:
    ``(T_j_i, H (6x6, left perturbation [rot, trans]), points used last)``. Association is
    projective (the pixel a point lands on) and gated; Huber weights at 1.5 robust sigmas."""
    T = np.array(T_j_i, dtype=np.float64)
    H6 = np.zeros((6, 6))
    used = 0
    for gate, n_it in schedule:
        for _ in range(n_it):
            p = src.X @ T[:3, :3].T + T[:3, 3]
            r, c, inside = _lookup(dst, p)
            ok = inside & dst.clean[r // 2, c // 2]
            q = dst.P[r, c]
            nq = dst.N[r // 2, c // 2]
            res = np.einsum("nk,nk->n", nq, p - q)
            ok &= np.abs(res) < gate
            # a normal facing away is another surface
            ok &= np.einsum("nk,nk->n", src.n @ T[:3, :3].T, nq) > 0.3
            used = int(ok.sum())
            if used < 12:
                return T, np.zeros((6, 6)), used
            p, nq, res = p[ok], nq[ok], res[ok]
            J = np.concatenate([np.cross(p, nq), nq], axis=1)
            s = max(1.4826 * float(np.median(np.abs(res))), 1e-3)
            w = np.minimum(1.0, 1.5 * s / np.maximum(np.abs(res), 1e-12))
            H6 = (J * w[:, None]).T @ J
            g = J.T @ (w * res)
            try:
                xi = -np.linalg.solve(H6 + 1e-9 * np.eye(6), g)
            except np.linalg.LinAlgError:
                return T, np.zeros((6, 6)), used
            dT = np.eye(4)
            dT[:3, :3] = so3_exp(xi[:3])
            dT[:3, 3] = xi[3:]
            T = dT @ T
            if np.linalg.norm(xi[:3]) < 1e-5 and np.linalg.norm(xi[3:]) < 1e-5:
                break
    return T, H6 / max(s, 1e-3) ** 2 if used else H6, used


def verify_pair(
    vi: View,
    vj: View,
    T_j_i: FloatArray,
    opt: VerifyOptions,
    schedule: tuple[tuple[float, int], ...] = REFINE_SCHEDULE,
) -> Verdict:
    """Refine ``T_j_i`` and judge it in both directions (see the module docstring)."""
    T, H6, _used = refine(vi, vj, T_j_i, schedule)
    ij = agreement(vi, vj, T, opt)
    ji = agreement(vj, vi, invert(T), opt)
    # an accurate hypothesis (features on texture) can be better than depth's optimum, which
    # biased or plane-dominated depth pulls aside: keep whichever agrees better
    ij0 = agreement(vi, vj, T_j_i, opt)
    ji0 = agreement(vj, vi, invert(T_j_i), opt)
    if _score(ij0, ji0) > _score(ij, ji):
        T, ij, ji = np.array(T_j_i, dtype=np.float64), ij0, ji0
    if min(ij.seen, ji.seen) < opt.min_seen:
        ok, reason = False, f"too little overlap ({min(ij.seen, ji.seen)} points seen < {opt.min_seen})"
    elif min(ij.share, ji.share) < opt.min_share:
        ok, reason = False, f"depth disagrees (agreement {min(ij.share, ji.share):.2f} < {opt.min_share})"
    elif max(ij.violation, ji.violation) > opt.max_violation:
        ok, reason = (
            False,
            (
                f"depth contradicts (free-space violations {max(ij.violation, ji.violation):.2f} "
                f"> {opt.max_violation})"
            ),
        )
    elif vi.band is not None and vj.band is not None and min(ij.ncc, ji.ncc) < opt.min_ncc:
        ok, reason = False, f"images disagree (NCC {min(ij.ncc, ji.ncc):.2f} < {opt.min_ncc})"
    else:
        ok, reason = True, "verified"
    return Verdict(T_j_i=T, ij=ij, ji=ji, ok=ok, reason=reason, H=H6)
