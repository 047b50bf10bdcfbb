"""Similarity alignment of pose sets: Umeyama on points, and the rotation-first alignment of
camera poses that the engine (batch priors, a moved reference) and the priors share."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def umeyama(
    src: FloatArray, dst: FloatArray, with_scale: bool = True
) -> tuple[float, FloatArray, FloatArray]:
    """``(s, R, t)`` minimizing ``sum |dst - (s R src + t)|^2`` over points (N, 3), N >= 3 (or
    N >= 2 without scale, which then leaves the rotation about their line free)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 2:
        raise ValueError(f"umeyama: expected two (N, 3) arrays with N >= 2, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float(np.mean(np.sum(xs**2, axis=1)))
    s = float(np.trace(np.diag(d) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def align_poses(
    T_src: list[FloatArray], T_dst: list[FloatArray], with_scale: bool = True
) -> tuple[float, FloatArray]:
    """The similarity ``(s, T)`` taking pose set ``T_src`` (camera-to-frame) onto ``T_dst``: the
    rotation from the cameras' orientations (the chordal mean of ``R_dst R_src^T``; camera centres
    alone leave it free on a straight bar), then scale and translation from the centres by least
    squares. Apply with :func:`apply_similarity`."""
    if len(T_src) != len(T_dst) or not T_src:
        raise ValueError(
            f"align_poses: expected two equally long, non-empty pose lists, got {len(T_src)}, {len(T_dst)}"
        )
    M = np.sum([Td[:3, :3] @ Ts[:3, :3].T for Ts, Td in zip(T_src, T_dst, strict=True)], axis=0)
    U, _d, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    C_src = np.array([T[:3, 3] for T in T_src]) @ R.T
    C_dst = np.array([T[:3, 3] for T in T_dst])
    xs, xd = C_src - C_src.mean(axis=0), C_dst - C_dst.mean(axis=0)
    var = float(np.sum(xs**2))
    s = float(np.sum(xs * xd) / var) if with_scale and var > 1e-18 else 1.0
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = C_dst.mean(axis=0) - s * C_src.mean(axis=0)
    return s, T


def apply_similarity(s: float, T: FloatArray, poses: list[FloatArray]) -> list[FloatArray]:
    """Map camera-to-frame poses through ``x -> s R x + t`` (rotations unscaled)."""
    out = []
    for P in poses:
        Q = np.eye(4)
        Q[:3, :3] = T[:3, :3] @ P[:3, :3]
        Q[:3, 3] = s * T[:3, :3] @ P[:3, 3] + T[:3, 3]
        out.append(Q)
    return out
