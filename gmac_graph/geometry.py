"""Rigid-body and pinhole geometry in the project's conventions.

Poses are ``T_ref_cam`` (camera-to-reference) 4x4 matrices or ``gtsam.Pose3``; camera axes are
OpenCV's (x right, y down, z forward); pixel centres sit at integer coordinates. ``T_j_i`` maps
points of camera i into camera j.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def check_pose_matrix(T: object, name: str, tol: float = 1e-5) -> FloatArray:
    """Return ``T`` as a float64 (4, 4) rigid transform or raise ``ValueError`` naming ``name``."""
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a 4x4 numeric matrix, got {T!r:.60}") from exc
    if M.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name}: expected finite numbers, got NaN or infinity")
    R = M[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1.0) > tol:
        raise ValueError(f"{name}: expected a rotation in the top-left 3x3 block (R^T R = I, det R = +1)")
    if np.abs(M[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        raise ValueError(f"{name}: expected the last row to be [0, 0, 0, 1], got {M[3].tolist()}")
    return M


def pose_from_matrix(T_ref_cam: FloatArray) -> gtsam.Pose3:
    """4x4 ``T_ref_cam`` -> ``gtsam.Pose3`` (the rotation is re-orthonormalized)."""
    M = np.asarray(T_ref_cam, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return gtsam.Pose3(gtsam.Rot3(R), np.ascontiguousarray(M[:3, 3]))


def matrix_from_pose(T_ref_cam: gtsam.Pose3) -> FloatArray:
    """``gtsam.Pose3`` -> 4x4 float64 matrix."""
    return np.asarray(T_ref_cam.matrix(), dtype=np.float64)


def invert(T_a_b: FloatArray) -> FloatArray:
    """Inverse of a rigid 4x4 transform: ``T_b_a``."""
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    T_b_a = np.eye(4)
    T_b_a[:3, :3] = R.T
    T_b_a[:3, 3] = -R.T @ t
    return T_b_a


def relative(T_ref_i: FloatArray, T_ref_j: FloatArray) -> FloatArray:
    """``T_j_i = T_ref_j^-1 T_ref_i``: maps points of camera i into camera j."""
    return invert(T_ref_j) @ T_ref_i


def skew(v: FloatArray) -> FloatArray:
    """Cross-product matrices of vectors: (..., 3) -> (..., 3, 3), ``skew(a) @ b = a x b``."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros((*v.shape[:-1], 3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def so3_exp(w: FloatArray) -> FloatArray:
    """Rodrigues: rotation vector (3,) in radians -> (3, 3) rotation matrix."""
    w = np.asarray(w, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    W = skew(w)
    if theta < 1e-12:
        return np.eye(3) + W
    return np.eye(3) + np.sin(theta) / theta * W + (1 - np.cos(theta)) / theta**2 * (W @ W)


def rotation_angle_deg(R: FloatArray) -> float:
    """Angle of a rotation matrix in degrees, robust near 0 and 180."""
    c = (np.trace(R) - 1.0) / 2.0
    s = np.linalg.norm(np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])) / 2.0
    return float(np.degrees(np.arctan2(s, np.clip(c, -1.0, 1.0))))


def rotation_error_deg(T_ref_gt: FloatArray, T_ref_est: FloatArray) -> float:
    """Angle of ``R_gt^T R_est`` in degrees."""
    return rotation_angle_deg(T_ref_gt[:3, :3].T @ T_ref_est[:3, :3])


def translation_error_mm(T_ref_gt: FloatArray, T_ref_est: FloatArray) -> float:
    """``|t_gt - t_est|`` in millimetres."""
    return float(np.linalg.norm(T_ref_gt[:3, 3] - T_ref_est[:3, 3]) * 1000.0)


def perturb(T_ref_cam: FloatArray, rot_deg: float, trans_m: float, rng: np.random.Generator) -> FloatArray:
    """Apply a rotation of exactly ``rot_deg`` about a random axis and a translation of exactly
    ``trans_m`` in a random direction (both in the reference frame) to a pose."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    out = np.array(T_ref_cam, dtype=np.float64)
    out[:3, :3] = so3_exp(axis * np.radians(rot_deg)) @ out[:3, :3]
    out[:3, 3] = out[:3, 3] + direction * trans_m
    return out


def check_intrinsics(K: object, name: str) -> FloatArray:
    """Return K as a float64 (3, 3) pinhole matrix or raise ``ValueError`` naming ``name``."""
    try:
        M = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a 3x3 numeric matrix") from exc
    if M.shape != (3, 3):
        raise ValueError(f"{name}: expected a 3x3 matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name}: expected finite numbers")
    if abs(np.linalg.det(M)) < 1e-9 or M[0, 0] == 0 or M[1, 1] == 0:
        raise ValueError(f"{name}: expected a non-singular pinhole matrix (fx, fy non-zero)")
    if np.abs(M[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-9:
        raise ValueError(f"{name}: expected the last row to be [0, 0, 1], got {M[2].tolist()}")
    return M


def project(K: FloatArray, p: FloatArray) -> FloatArray:
    """Pinhole projection ``K p / p_z``: points (..., 3) in camera axes -> pixels (..., 2).
    Precondition: p_z > 0 (callers mask the rest)."""
    z = p[..., 2]
    safe_z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    out = np.empty((*p.shape[:-1], 2))
    # written into one array (no stacked temporaries: this runs in every factor callback), the
    # same operations in the same order; a zero skew adds nothing and is left out
    u, v = out[..., 0], out[..., 1]
    np.multiply(K[0, 0], p[..., 0], out=u)
    u /= safe_z
    if K[0, 1] != 0.0:
        u += K[0, 1] * p[..., 1] / safe_z
    u += K[0, 2]
    np.multiply(K[1, 1], p[..., 1], out=v)
    v /= safe_z
    v += K[1, 2]
    return out


def project_jacobian(K: FloatArray, p: FloatArray) -> FloatArray:
    """d(pi(p))/dp for points (..., 3): (..., 2, 3)."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    J = np.zeros((*p.shape[:-1], 2, 3))
    J[..., 0, 0] = fx / z
    J[..., 0, 1] = s / z
    J[..., 0, 2] = -(fx * x + s * y) / z**2
    J[..., 1, 1] = fy / z
    J[..., 1, 2] = -fy * y / z**2
    return J


def project_pullback(K: FloatArray, p: FloatArray, g: FloatArray) -> FloatArray:
    """``g @ d(pi(p))/dp`` for row vectors ``g`` (N, 2) at points ``p`` (N, 3): (N, 3), the entries
    of :func:`project_jacobian` without forming the (N, 2, 3) array (the factors' callbacks)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    z2 = z**2
    g0, g1 = g[:, 0], g[:, 1]
    out = np.empty((len(p), 3))
    np.multiply(g0, fx / z, out=out[:, 0])
    np.add(g0 * (s / z), g1 * (fy / z), out=out[:, 1])
    np.add(g0 * (-(fx * x + s * y) / z2), g1 * (-fy * y / z2), out=out[:, 2])
    return out


def rays(K: FloatArray, uv: FloatArray) -> FloatArray:
    """``K^-1 [u, v, 1]`` for pixels (..., 2): rays (..., 3) with z = 1."""
    Kinv = np.linalg.inv(K)
    h = np.concatenate([uv, np.ones((*uv.shape[:-1], 1))], axis=-1)
    return h @ Kinv.T


def backproject(K: FloatArray, uv: FloatArray, z: FloatArray) -> FloatArray:
    """Lift pixels (..., 2) with depths (...) to points (..., 3): ``z K^-1 [u, v, 1]``."""
    return rays(K, uv) * np.asarray(z)[..., None]


def transform(T_b_a: FloatArray, X_a: FloatArray) -> FloatArray:
    """Apply a 4x4 transform to points (..., 3)."""
    return X_a @ T_b_a[:3, :3].T + T_b_a[:3, 3]
