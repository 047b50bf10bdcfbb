"""A sparse keypoint reprojection factor (beyond the paper).

A feature of camera i at pixel ``u_i`` with sensor depth is lifted to ``X_i``; its match in camera j
was observed at ``u_j``. ``r = (pi_j(T_ref_j^-1 T_ref_i X_i) - u_j) / sigma_px``, two rows per
match. Unlike depth alone it pins the directions a surface does not (sliding along planes, small
overlap), because the match says *which* surface point it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.factors.common import (
    pair_factor,
    relative_rotation,
    source_jacobian,
    target_jacobian,
)
from gmac_graph.geometry import project, project_jacobian

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class KeypointMeasurement:
    X_i: FloatArray  # (N, 3) keypoints of camera i lifted with its depth
    uv_j: FloatArray  # (N, 2) their matches in camera j
    K_j: FloatArray
    inv_sigma_px: float


@dataclass
class KeypointResidual:
    r: FloatArray  # (2N,)
    raw_px: FloatArray  # (N, 2)
    J_i: FloatArray | None  # (2N, 6)
    J_j: FloatArray | None


def keypoint_residual(
    R_ref_i: FloatArray,
    t_ref_i: FloatArray,
    R_ref_j: FloatArray,
    t_ref_j: FloatArray,
    m: KeypointMeasurement,
    want_jacobians: bool,
) -> KeypointResidual:
    R_j_i, t_j_i = relative_rotation(R_ref_i, t_ref_i, R_ref_j, t_ref_j)
    p_j = m.X_i @ R_j_i.T + t_j_i
    valid = p_j[:, 2] > 1e-3
    raw = np.where(valid[:, None], project(m.K_j, p_j) - m.uv_j, 0.0)
    r = (raw * m.inv_sigma_px).reshape(-1)
    if not want_jacobians:
        return KeypointResidual(r=r, raw_px=raw, J_i=None, J_j=None)
    g_p = project_jacobian(m.K_j, p_j) * (m.inv_sigma_px * valid)[:, None, None]
    J_j = target_jacobian(p_j[:, None, :], g_p)
    J_i = source_jacobian(m.X_i[:, None, :], g_p @ R_j_i)
    n = len(m.X_i)
    return KeypointResidual(r=r, raw_px=raw, J_i=J_i.reshape(2 * n, 6), J_j=J_j.reshape(2 * n, 6))


def keypoint_factor(
    key_i: int, key_j: int, m: KeypointMeasurement, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    return pair_factor(keypoint_residual, key_i, key_j, m, noise)
