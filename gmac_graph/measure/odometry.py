"""Each camera's own motion between the steps of a moving rig, and the hand-eye solution for the
extrinsics from those motions.

Odometry: keypoints matched between a camera's captures at consecutive steps, lifted with its depth
and registered by PnP-RANSAC (:mod:`gmac_graph.measure.features`), chained, then refined by the
project's own depth + photometric alignment over all of the camera's steps at once (the moving-rig
solve of :mod:`gmac_graph.solve.motion` with the camera as a one-camera rig).

Hand-eye: with ``X_t`` the rig's (the reference camera's) pose at step t and ``P_t`` camera c's
own, both relative to step 0, ``X_t E = E P_t`` for the extrinsics ``E = T_ref_cam``: the classical
``AX = XB`` over every pair of steps (``A = X_a^-1 X_b``, ``B = P_a^-1 P_b``). The rotation follows
from the rotation vectors, ``log R_A = R_E log R_B`` (an orthogonal Procrustes / Kabsch fit, as in
Park and Martin), the translation from ``(R_A - I) t_E = R_E t_B - t_A`` by least squares. Where
every rotation is about one axis k (planar motion) the rotation vectors fix only where k lies in
the camera; the rotation about k then comes from the translations, and the translation along k is
unobserved by motion (it is returned as 0, with the axis, for a caller to resolve from overlap).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import invert, skew
from gmac_graph.measure.association import Measured
from gmac_graph.measure.features import FeatureCache, match_keypoints
from gmac_graph.options import NoiseOptions
from gmac_graph.rig import RigBatch

FloatArray = NDArray[np.float64]


def _log_so3(R: FloatArray) -> FloatArray:
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return np.asarray(rvec, dtype=np.float64).reshape(3)


def _exp_so3(w: object) -> FloatArray:
    R, _ = cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def pnp_step(
    a: RigBatch,
    b: RigBatch,
    cam: int,
    noise: NoiseOptions,
    max_keypoints: int = 800,
    cache: FeatureCache | None = None,
) -> FloatArray | None:
    """Camera ``cam``'s pose at ``b`` in its own frame at ``a`` (``T_a_b``) from keypoints matched
    between the two captures and PnP-RANSAC, or None with too few consistent matches (tried again
    with more keypoints). ``cache``: features detected before (:class:`FeatureCache`)."""
    for k in (max_keypoints, 3 * max_keypoints):
        out = pnp_views(a, cam, b, cam, noise, k, cache)
        if out is not None:
            return out[0]
    return None


def pnp_views(
    a: RigBatch,
    cam_a: int,
    b: RigBatch,
    cam_b: int,
    noise: NoiseOptions,
    max_keypoints: int = 800,
    cache: FeatureCache | None = None,
) -> tuple[FloatArray, int] | None:
    """The pose of view (``b``, ``cam_b``) in the frame of view (``a``, ``cam_a``) (``T_a_b``) from
    keypoints of a lifted with its depth, matched in b, PnP-RANSAC then refined on the inliers;
    with the number of inliers. None with fewer than 12 consistent matches."""
    pair = RigBatch(
        camera_ids=["a", "b"],
        K=[a.K[cam_a], b.K[cam_b]],
        reference=0,
        depths=[a.depths[cam_a], b.depths[cam_b]],
        images=[a.images[cam_a], b.images[cam_b]],
        n_frames=1,
    )
    kp = match_keypoints(pair, max_keypoints, 12, noise, [(0, 1)], cache).get((0, 1))
    if kp is None or len(kp.X_i) < 12:
        return None
    cam = cam_b
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        kp.X_i, kp.uv_j, b.K[cam], None, iterationsCount=200, reprojectionError=2.0, confidence=0.999,
        flags=cv2.SOLVEPNP_EPNP,
    )  # fmt: skip
    if not ok or inl is None or len(inl) < 12:
        return None
    idx = np.asarray(inl, dtype=np.intp).reshape(-1)
    ok, rvec, tvec = cv2.solvePnP(
        kp.X_i[idx], kp.uv_j[idx], b.K[cam], None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE
    )
    T_b_a = np.eye(4)
    T_b_a[:3, :3] = _exp_so3(rvec.reshape(3))
    T_b_a[:3, 3] = tvec.reshape(3)
    return invert(T_b_a), len(idx)


@dataclass
class HandEye:
    """The hand-eye estimate of one camera's extrinsics and what the motion left unobserved."""

    T_ref_cam: FloatArray
    planar_axis: FloatArray | None  # rotation about one axis only (rig frame): its translation along it is 0
    rot_residual_deg: float
    trans_residual_m: float
    stats: dict[str, Any] = field(default_factory=dict)


def _pairs(n: int) -> list[tuple[int, int]]:
    return [(a, b) for a in range(n) for b in range(a + 1, n)]


def hand_eye(X: list[FloatArray], P: list[FloatArray], min_rot_deg: float = 2.0) -> HandEye:
    """``E`` with ``X_t E = E P_t`` (both lists relative to step 0): see the module docstring."""
    A, B = [], []
    for a, b in _pairs(len(X)):
        Ra = invert(X[a]) @ X[b]
        Rb = invert(P[a]) @ P[b]
        A.append(Ra)
        B.append(Rb)
    alpha = np.array([_log_so3(T[:3, :3]) for T in A])  # rig
    beta = np.array([_log_so3(T[:3, :3]) for T in B])  # camera
    big = np.linalg.norm(alpha, axis=1) > np.radians(min_rot_deg)
    if big.sum() < 1:
        raise ValueError("hand-eye: the rig did not rotate (at least 2 deg between two steps is needed)")
    M = alpha[big].T @ beta[big]  # sum of alpha beta^T: R_E = argmax tr(R^T M)
    U, s, Vt = np.linalg.svd(M)
    planar = s[1] < 0.1 * s[0]
    if not planar:
        D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
        R = U @ D @ Vt
        Ms, ys = [], []
        for Ta, Tb in zip(A, B, strict=True):
            Ms.append(Ta[:3, :3] - np.eye(3))
            ys.append(R @ Tb[:3, 3] - Ta[:3, 3])
        t = np.linalg.lstsq(np.concatenate(Ms), np.concatenate(ys), rcond=None)[0]
        axis = None
    else:
        # the axis in both frames (sign-aligned), then the rotation about it from the translations
        sgn = np.sign(alpha[big] @ alpha[big][0])[:, None]
        k = (alpha[big] * sgn).sum(axis=0)
        k /= np.linalg.norm(k)
        kc = (beta[big] * sgn).sum(axis=0)
        kc /= np.linalg.norm(kc)
        R0 = _align(kc, k)
        e1 = np.cross(k, [1.0, 0.0, 0.0] if abs(k[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(k, e1)
        basis = np.stack([e1, e2], axis=1)  # t_E = basis @ (p, q)
        rows, ys = [], []
        for Ta, Tb in zip(A, B, strict=True):
            v = R0 @ Tb[:3, 3]
            v_par = (k @ v) * k
            rows.append(
                np.concatenate(
                    [(Ta[:3, :3] - np.eye(3)) @ basis, -(v - v_par)[:, None], -np.cross(k, v)[:, None]],
                    axis=1,
                )
            )
            ys.append(v_par - Ta[:3, 3])
        sol = np.linalg.lstsq(np.concatenate(rows), np.concatenate(ys), rcond=None)[0]
        psi = float(np.arctan2(sol[3], sol[2]))
        R = _exp_so3(k * psi) @ R0
        Ms, ys2 = [], []
        for Ta, Tb in zip(A, B, strict=True):
            Ms.append((Ta[:3, :3] - np.eye(3)) @ basis)
            ys2.append(R @ Tb[:3, 3] - Ta[:3, 3])
        t = basis @ np.linalg.lstsq(np.concatenate(Ms), np.concatenate(ys2), rcond=None)[0]
        axis = k
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = t
    rot_res, trans_res = motion_residuals(X, P, E)
    return HandEye(
        T_ref_cam=E,
        planar_axis=axis,
        rot_residual_deg=rot_res,
        trans_residual_m=trans_res,
        stats={"motions": int(big.sum()), "singular_values": s.tolist()},
    )


def motion_residuals(X: list[FloatArray], P: list[FloatArray], E: FloatArray) -> tuple[float, float]:
    """How far extrinsics ``E`` are from explaining a camera's own motion ``P`` by the rig's ``X``
    (both relative to step 0): the median over every pair of steps of ``(X_ab E)^-1 E P_ab``'s
    rotation (deg) and translation (m)."""
    rot_res, trans_res = [], []
    for a, b in _pairs(len(X)):
        D = invert(invert(X[a]) @ X[b] @ E) @ (E @ (invert(P[a]) @ P[b]))
        rot_res.append(np.degrees(np.linalg.norm(_log_so3(D[:3, :3]))))
        trans_res.append(np.linalg.norm(D[:3, 3]))
    return float(np.median(rot_res)), float(np.median(trans_res))


def _align(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        w = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return _exp_so3(np.pi * w / float(np.linalg.norm(w)))
    V = skew(v)
    out: FloatArray = np.eye(3) + V + V @ V * (1.0 / (1.0 + c))
    return out


class DepthAgreement:
    """How many of a probe of each source view's sampled points land on the target view's depth
    within a tolerance, per view pair of a fixed list, at any view poses: the pairs' points,
    intrinsics and target depths laid out once, every evaluation one vectorized pass (the offset
    search evaluates the same pairs at dozens of poses)."""

    def __init__(self, batch: RigBatch, m: Measured, pairs: list[tuple[int, int]], probe: int = 200) -> None:
        self.pairs = list(pairs)
        used = [
            k
            for k, (i, j) in enumerate(self.pairs)
            if m.sources[i] is not None and batch.depths[j] is not None
        ]
        self.used = np.array(used, dtype=np.int64)
        self.src = np.array([self.pairs[k][0] for k in used], dtype=np.int64)
        self.tgt = np.array([self.pairs[k][1] for k in used], dtype=np.int64)
        P = len(used)
        self.X = np.zeros((P, probe, 3))
        self.has = np.zeros((P, probe), dtype=bool)
        for r, i in enumerate(self.src):
            s = m.sources[int(i)]
            assert s is not None
            X = s.X[:probe]
            self.X[r, : len(X)] = X
            self.has[r, : len(X)] = True
        # every target view's first frame of depth, flat, and where each starts
        targets = sorted(set(self.tgt.tolist()))
        start, flat, offset, shape = 0, [], {}, {}
        for j in targets:
            stack = batch.depths[j]
            assert stack is not None
            offset[j], shape[j] = start, stack.raw.shape[1:]
            flat.append(stack.raw[0].reshape(-1))
            start += stack.raw[0].size
        self.depth = np.concatenate(flat) if flat else np.zeros(0)
        self.offset = np.array([offset[int(j)] for j in self.tgt], dtype=np.int64)
        self.H = np.array([shape[int(j)][0] for j in self.tgt], dtype=np.int64)
        self.W = np.array([shape[int(j)][1] for j in self.tgt], dtype=np.int64)
        K = np.array([batch.K[int(j)] for j in self.tgt]).reshape(P, 3, 3)
        self.fx, self.fy = K[:, 0, 0, None], K[:, 1, 1, None]
        self.cx, self.cy = K[:, 0, 2, None], K[:, 1, 2, None]

    def counts(self, W: list[FloatArray], tol_m: float) -> NDArray[np.int64]:
        """Per pair of the list (0 for a pair without points or depth), at view poses ``W``."""
        out = np.zeros(len(self.pairs), dtype=np.int64)
        if not len(self.used):
            return out
        V = np.asarray(W)
        R_ref_j, t_ref_j = V[self.tgt, :3, :3], V[self.tgt, :3, 3]
        R_ref_i, t_ref_i = V[self.src, :3, :3], V[self.src, :3, 3]
        R_j_i = np.matmul(R_ref_j.transpose(0, 2, 1), R_ref_i)
        t_j_i = np.einsum("pba,pb->pa", R_ref_j, t_ref_i - t_ref_j)
        p = np.matmul(self.X, R_j_i.transpose(0, 2, 1)) + t_j_i[:, None, :]
        front = p[..., 2] > 0.05
        z = np.where(front, p[..., 2], 1.0)
        u = np.rint(self.fx * p[..., 0] / z + self.cx).astype(np.int64)
        v = np.rint(self.fy * p[..., 1] / z + self.cy).astype(np.int64)
        inside = self.has & front & (u >= 0) & (u < self.W[:, None]) & (v >= 0) & (v < self.H[:, None])
        d = np.zeros(p.shape[:2])
        d[inside] = self.depth[(self.offset[:, None] + v * self.W[:, None] + u)[inside]]
        ok = inside & (d > 0) & (np.abs(d - p[..., 2]) < tol_m)
        out[self.used] = ok.sum(axis=1)
        return out


def search_along(
    batch: RigBatch,
    m: Measured,
    poses: Any,
    axis: FloatArray,
    pairs: list[tuple[int, int]],
    span_m: float = 0.3,
    step_m: float = 0.02,
) -> tuple[float, int]:
    """The offset along ``axis`` (metres, in ``[-span_m, span_m]``) at which ``pairs`` of views
    agree most; ``poses(offset)`` gives the view poses. Coarse, then at a quarter of the step."""
    best = (0.0, -1)
    probe = DepthAgreement(batch, m, pairs)
    for grid, tol in ((np.arange(-span_m, span_m + 1e-9, step_m), 0.03), (None, 0.015)):
        if grid is None:
            grid = best[0] + np.arange(-step_m, step_m + 1e-9, step_m / 4.0)
            best = (best[0], -1)
        for h in grid:
            score = int(probe.counts(poses(float(h)), tol).sum())
            if score > best[1]:
                best = (float(h), score)
    return best


def rotate_axis(T: FloatArray, axis: FloatArray, offset: float) -> FloatArray:
    """``T`` shifted by ``offset`` along ``axis`` (rig frame)."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + offset * np.asarray(axis)
    return out


@dataclass
class RigHandEye:
    """The joint hand-eye of a rig: every camera's extrinsics and the rig path from all the
    cameras' odometry at once (:func:`rig_hand_eye`)."""

    T_ref_cam: dict[int, FloatArray]
    T_rig0_rigt: list[FloatArray]
    stats: dict[str, Any] = field(default_factory=dict)
    closures: int = 0  # loop closures used


def _motion_factor(key_a: int, key_b: int, key_e: int, B: gtsam.Pose3, noise: Any) -> gtsam.CustomFactor:
    """``Log(B^-1 (X_a E)^-1 (X_b E))``: camera motion ``B`` measured between two steps against
    the rig poses ``X_a``, ``X_b`` and the extrinsics ``E``."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None) -> FloatArray:
        Xa, Xb, E = values.atPose3(key_a), values.atPose3(key_b), values.atPose3(key_e)
        if H is None:
            return np.asarray(gtsam.Pose3.Logmap(B.between(Xa.compose(E).between(Xb.compose(E)))))
        Ja_x, Ja_e, Jb_x, Jb_e = (np.zeros((6, 6), order="F") for _ in range(4))
        Va, Vb = Xa.compose(E, Ja_x, Ja_e), Xb.compose(E, Jb_x, Jb_e)
        Jd_a, Jd_b = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        D = Va.between(Vb, Jd_a, Jd_b)
        J_log = np.zeros((6, 6), order="F")
        r = np.asarray(gtsam.Pose3.Logmap(B.between(D), J_log))  # B.between(D)'s Jacobian in D: I
        H[0] = J_log @ Jd_a @ Ja_x
        H[1] = J_log @ Jd_b @ Jb_x
        H[2] = J_log @ (Jd_a @ Ja_e + Jd_b @ Jb_e)
        return r

    return gtsam.CustomFactor(noise, [key_a, key_b, key_e], error)


@dataclass(frozen=True)
class Closure:
    """Camera ``cam_b``'s view at step ``step_b`` registered in camera ``cam_a``'s view at step
    ``step_a`` (``T_a_b``, e.g. by the cross-time alignment of the two views): a loop closure of
    the rig path, ``(X_a E_a)^-1 X_b E_b = T_a_b``."""

    cam_a: int
    step_a: int
    cam_b: int
    step_b: int
    T_a_b: FloatArray


_View = tuple[int, int | None, gtsam.Pose3]  # a view: its rig pose's key, its extrinsics' key or ...
# None, and then its extrinsics (held)


def _closure_factor(a: _View, b: _View, T_a_b: gtsam.Pose3, noise: Any) -> gtsam.CustomFactor:
    """``Log(T_a_b^-1 (X_a E_a)^-1 (X_b E_b))`` over the rig poses and the extrinsics that are
    variables (a view whose extrinsics key is None holds its extrinsics)."""
    keys = [k for k in (a[0], a[1], b[0], b[1]) if k is not None]

    def view(values: gtsam.Values, v: _View, J: list[FloatArray] | None) -> gtsam.Pose3:
        X = values.atPose3(v[0])
        E = values.atPose3(v[1]) if v[1] is not None else v[2]
        return X.compose(E) if J is None else X.compose(E, J[0], J[1])

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None) -> FloatArray:
        if H is None:
            return np.asarray(
                gtsam.Pose3.Logmap(T_a_b.between(view(values, a, None).between(view(values, b, None))))
            )
        Ja, Jb = (
            [np.zeros((6, 6), order="F") for _ in range(2)],
            [np.zeros((6, 6), order="F") for _ in range(2)],
        )
        Va, Vb = view(values, a, Ja), view(values, b, Jb)
        Jd_a, Jd_b, J_log = (np.zeros((6, 6), order="F") for _ in range(3))
        D = Va.between(Vb, Jd_a, Jd_b)
        r = np.asarray(gtsam.Pose3.Logmap(T_a_b.between(D), J_log))  # T_a_b.between(D)'s Jacobian in D: I
        blocks = [J_log @ Jd_a @ Ja[0]] + ([J_log @ Jd_a @ Ja[1]] if a[1] is not None else [])
        blocks += [J_log @ Jd_b @ Jb[0]] + ([J_log @ Jd_b @ Jb[1]] if b[1] is not None else [])
        for k, J in enumerate(blocks):
            H[k] = J
        return r

    return gtsam.CustomFactor(noise, keys, error)


def rig_hand_eye(
    trajectories: dict[int, list[FloatArray]],
    reference: int,
    E_start: dict[int, FloatArray],
    sigma_rot_deg: float = 0.1,
    sigma_trans_m: float = 0.005,
    rounds: int = 3,
    prior_sigmas: tuple[float, float] = (30.0, 1.0),
    closures: Sequence[Closure] = (),
    held: dict[int, FloatArray] | None = None,
    closure_sigmas: tuple[float, float] = (0.1, 0.005),
) -> RigHandEye:
    """Every camera's extrinsics ``T_ref_cam`` and the rig path ``T_rig0_rigt`` from the cameras'
    own motion between consecutive steps at once: per camera c and step t a factor
    ``X_{t-1}^-1 X_t E_c = E_c B_t`` (``B_t = P_{t-1}^-1 P_t``, its odometry; the reference's
    ``E`` is the identity), solved by Levenberg-Marquardt from ``E_start`` (the per-camera
    :func:`hand_eye`) and the reference's odometry.

    Where :func:`hand_eye` takes the rig path from the reference camera alone and weighs every
    pair of steps alike (a poor step of one camera's odometry enters every pair it spans, about
    half of them), here the rig path is what all the cameras' motions agree on and each step of
    each camera is one measurement under a Cauchy kernel, so a poor step is outvoted by the
    others' and weighed down (a Huber kernel in the first round, Cauchy after). Each camera's
    noise is then re-estimated from its own residuals (the median rotation and translation
    residual per axis, at least half the given sigmas) and the problem solved again (``rounds``
    in all). A weak prior (``prior_sigmas``: deg, m) at ``E_start`` holds what the motion leaves
    unobserved (with rotation about one axis only: the translation along it); a tighter one
    would pull the rotation about the axis, which the motion observes weakly, to the start.
    ``closures`` (views of two cameras at two different steps registered to each other, under the
    round's kernel with ``closure_sigmas``: deg, m) tie the rig path across time where the
    odometry drifts; a closure may name a camera of ``held`` (extrinsics known, not solved) or the
    reference, and one naming a camera neither solved nor held is left out.
    ``stats``: per camera (its index, a string) its sigmas and the steps down-weighted (residual
    over 3 sigma)."""
    n_steps = len(trajectories[reference])
    cams = sorted(trajectories)
    free = [c for c in cams if c != reference]

    def xk(t: int) -> int:
        return int(gtsam.symbol("x", t))

    def ek(c: int) -> int:
        return int(gtsam.symbol("e", c))

    B = {
        c: [gtsam.Pose3(invert(trajectories[c][t - 1]) @ trajectories[c][t]) for t in range(1, n_steps)]
        for c in cams
    }
    values = gtsam.Values()
    for t, T in enumerate(trajectories[reference]):
        values.insert(xk(t), gtsam.Pose3(T))
    for c in free:
        values.insert(ek(c), gtsam.Pose3(E_start[c]))
    sig = {c: (np.radians(sigma_rot_deg), sigma_trans_m) for c in cams}
    stats: dict[str, Any] = {}
    fixed = {reference: np.eye(4)} | dict(held or {})
    for cl in closures:
        if cl.step_a == cl.step_b or cl.cam_a == cl.cam_b:
            raise ValueError(
                "closures: expected two cameras at two steps, got "
                f"{cl.cam_a}@{cl.step_a}, {cl.cam_b}@{cl.step_b}"
            )
    used = [cl for cl in closures if all(c in free or c in fixed for c in (cl.cam_a, cl.cam_b))]
    closure_noise = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([np.radians(closure_sigmas[0])] * 3 + [closure_sigmas[1]] * 3)
    )

    def side(c: int, t: int) -> _View:
        return (xk(t), ek(c), gtsam.Pose3()) if c in free else (xk(t), None, gtsam.Pose3(fixed[c]))

    mest = gtsam.noiseModel.mEstimator
    weak = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([np.radians(prior_sigmas[0])] * 3 + [prior_sigmas[1]] * 3)
    )
    for k in range(max(1, rounds)):
        # the first round convex (Huber): from the reference's path, a Cauchy kernel would keep it
        # and weigh the others' disagreeing steps down from the start; then Cauchy
        kernel = mest.Huber.Create(1.345) if k == 0 else mest.Cauchy.Create(1.0)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(xk(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        for c in free:
            graph.add(gtsam.PriorFactorPose3(ek(c), gtsam.Pose3(E_start[c]), weak))
        for c in cams:
            base = gtsam.noiseModel.Diagonal.Sigmas(np.array([sig[c][0]] * 3 + [sig[c][1]] * 3))
            noise = gtsam.noiseModel.Robust.Create(kernel, base)
            for t in range(1, n_steps):
                if c == reference:
                    graph.add(gtsam.BetweenFactorPose3(xk(t - 1), xk(t), B[c][t - 1], noise))
                else:
                    graph.add(_motion_factor(xk(t - 1), xk(t), ek(c), B[c][t - 1], noise))
        loop = gtsam.noiseModel.Robust.Create(kernel, closure_noise)
        for cl in used:
            graph.add(
                _closure_factor(
                    side(cl.cam_a, cl.step_a), side(cl.cam_b, cl.step_b), gtsam.Pose3(cl.T_a_b), loop
                )
            )
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        # each camera's noise from its own residuals (robust), then solve again
        for c in cams:
            E = np.eye(4) if c == reference else values.atPose3(ek(c)).matrix()
            res = []
            for t in range(1, n_steps):
                A = invert(values.atPose3(xk(t - 1)).matrix()) @ values.atPose3(xk(t)).matrix()
                D = invert(B[c][t - 1].matrix()) @ invert(E) @ A @ E
                res.append((np.linalg.norm(_log_so3(D[:3, :3])), np.linalg.norm(D[:3, 3])))
            r = np.asarray(res)
            med = np.median(r, axis=0) / np.sqrt(3.0)  # per axis of a 3-vector
            sig[c] = (
                max(float(med[0]), 0.5 * np.radians(sigma_rot_deg)),
                max(float(med[1]), 0.5 * sigma_trans_m),
            )
            stats[str(c)] = {
                "sigma_deg_m": [float(np.degrees(sig[c][0])), sig[c][1]],
                "downweighted_steps": [
                    t + 1
                    for t, (a, b) in enumerate(r)
                    if a > 3 * np.sqrt(3.0) * sig[c][0] or b > 3 * np.sqrt(3.0) * sig[c][1]
                ],
            }
    return RigHandEye(
        T_ref_cam={c: values.atPose3(ek(c)).matrix() for c in free},
        T_rig0_rigt=[values.atPose3(xk(t)).matrix() for t in range(n_steps)],
        stats=stats,
        closures=len(used),
    )
