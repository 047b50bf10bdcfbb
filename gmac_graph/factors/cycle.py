"""The multi-view cycle factor of a camera triplet (paper eq. 8-11; docs/method.md).

From a pixel u of camera i with depth: ``p_j = T_j^-1 T_i X_i``, ``u_j = pi_j(p_j)``, lifted again
with j's depth ``X^_j = D_j(u_j) K_j^-1 [u_j, 1]``; on to k the same way; back to i:
``p_i = T_i^-1 T_k X^_k`` and ``r = w (pi_i(p_i) - u)``, two rows per point, in (weighted) pixels.
The Jacobians run through both depth lookups (the depth gradient enters via the lift).

As every depth term here, both lookups are frozen at association as local planes
(``D(u) ~ z0 + g . (u - uv0)``): the rows that count are fixed, and the cost is smooth.

Under absolute poses the cycle residual reduces exactly to two depth residuals along viewing rays
(docs/method.md): it re-reads the pair factor's information. The solve therefore weights it by
``lambda`` (eq. 12) and leaves it out of the covariance and of the per-camera status.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.factors.common import pose_parts, relative_rotation, source_jacobian, target_jacobian
from gmac_graph.geometry import project, project_jacobian

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class CycleMeasurement:
    uv_i: FloatArray  # (N, 2) pixels of camera i
    X_i: FloatArray  # (N, 3) those pixels lifted with i's depth
    K_i: FloatArray
    K_j: FloatArray
    K_k: FloatArray
    plane_j: tuple[FloatArray, FloatArray, FloatArray]  # (uv0 (N, 2), z0 (N,), grad (N, 2)) in j
    plane_k: tuple[FloatArray, FloatArray, FloatArray]  # ... and in k
    weight: float  # sqrt(lambda) / sigma_px


@dataclass
class CycleResidual:
    r: FloatArray  # (2N,) weighted pixels, [du_0, dv_0, du_1, dv_1, ...]
    valid: NDArray[np.bool_]  # (N,)
    raw_px: FloatArray  # (N, 2)
    J: tuple[FloatArray, FloatArray, FloatArray] | None  # each (2N, 6): i, j, k
    uv_j: FloatArray  # (N, 2) where the chain crossed camera j
    uv_k: FloatArray  # (N, 2) ... and camera k


def _lift_jacobian(K: FloatArray, uv: FloatArray, depth: FloatArray, grad: FloatArray) -> FloatArray:
    """d/du of ``D(u) K^-1 [u, 1]``: (N, 3, 2)."""
    Kinv = np.linalg.inv(K)
    ray = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ Kinv.T
    L: FloatArray = ray[:, :, None] * grad[:, None, :] + depth[:, None, None] * Kinv[None, :, :2]
    return L


def _plane(plane: tuple[FloatArray, FloatArray, FloatArray], uv: FloatArray) -> tuple[FloatArray, FloatArray]:
    uv0, z0, grad = plane
    return z0 + np.einsum("nk,nk->n", grad, uv - uv0), grad


def cycle_residual(
    poses: tuple[tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray]],
    m: CycleMeasurement,
    want_jacobians: bool,
) -> CycleResidual:
    """Cycle residuals i -> j -> k -> i for poses ((R_ref_i, t_ref_i), (R_ref_j, ...), (R_ref_k, ...))."""
    (R_i, t_i), (R_j, t_j), (R_k, t_k) = poses
    R_ji, t_ji = relative_rotation(R_i, t_i, R_j, t_j)
    R_kj, t_kj = relative_rotation(R_j, t_j, R_k, t_k)
    R_ik, t_ik = relative_rotation(R_k, t_k, R_i, t_i)
    p_j = m.X_i @ R_ji.T + t_ji
    u_j = project(m.K_j, p_j)
    d_j, g_j = _plane(m.plane_j, u_j)
    Xh_j = np.concatenate([u_j, np.ones((len(u_j), 1))], axis=1) @ np.linalg.inv(m.K_j).T * d_j[:, None]
    p_k = Xh_j @ R_kj.T + t_kj
    u_k = project(m.K_k, p_k)
    d_k, g_k = _plane(m.plane_k, u_k)
    Xh_k = np.concatenate([u_k, np.ones((len(u_k), 1))], axis=1) @ np.linalg.inv(m.K_k).T * d_k[:, None]
    p_i = Xh_k @ R_ik.T + t_ik
    u_i = project(m.K_i, p_i)
    valid = np.ones(len(u_i), dtype=bool)  # decided at association
    raw = u_i - m.uv_i
    r = (raw * m.weight).reshape(-1)
    if not want_jacobians:
        return CycleResidual(r=r, valid=valid, raw_px=raw, J=None, uv_j=u_j, uv_k=u_k)
    # reverse-mode chain rule, both residual rows at once: every g_* is (N, 2, 3) or (N, 2, 2)
    w = m.weight
    g_pi = project_jacobian(m.K_i, p_i) * w
    J_i = target_jacobian(p_i[:, None, :], g_pi)
    g_Xk = g_pi @ R_ik
    J_k = source_jacobian(Xh_k[:, None, :], g_Xk)
    g_uk = g_Xk @ _lift_jacobian(m.K_k, u_k, d_k, g_k)
    g_pk = g_uk @ project_jacobian(m.K_k, p_k)
    J_k = J_k + target_jacobian(p_k[:, None, :], g_pk)
    g_Xj = g_pk @ R_kj
    J_j = source_jacobian(Xh_j[:, None, :], g_Xj)
    g_uj = g_Xj @ _lift_jacobian(m.K_j, u_j, d_j, g_j)
    g_pj = g_uj @ project_jacobian(m.K_j, p_j)
    J_j = J_j + target_jacobian(p_j[:, None, :], g_pj)
    g_Xi = g_pj @ R_ji
    J_i = J_i + source_jacobian(m.X_i[:, None, :], g_Xi)
    n = len(m.X_i)
    return CycleResidual(
        r=r,
        valid=valid,
        raw_px=raw,
        J=(J_i.reshape(2 * n, 6), J_j.reshape(2 * n, 6), J_k.reshape(2 * n, 6)),
        uv_j=u_j,
        uv_k=u_k,
    )


def _error(
    keys: tuple[int, int, int],
    m: CycleMeasurement,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[FloatArray] | None,
) -> FloatArray:
    poses = (pose_parts(values, keys[0]), pose_parts(values, keys[1]), pose_parts(values, keys[2]))
    res = cycle_residual(poses, m, H is not None)
    if H is not None:
        assert res.J is not None
        H[0], H[1], H[2] = res.J
    return res.r


def cycle_factor(
    keys: tuple[int, int, int], m: CycleMeasurement, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """One ``CustomFactor`` over the triplet's three pose keys, 2N rows."""
    return gtsam.CustomFactor(noise, list(keys), partial(_error, keys, m))
