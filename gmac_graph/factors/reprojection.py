"""The reprojection-depth factor of a camera pair (paper eq. 6-7; design.md, constraint 1).

For an ordered pair (i, j) and points ``X_i`` of camera i (pixels lifted with i's depth):
``p_j = T_ref_j^-1 T_ref_i X_i`` and ``r = (p_z - D_j(pi_j(p_j))) / sigma``, one row per point.
A point that leaves the image or lands on an invalid depth cell gives residual 0 and zero
Jacobian rows; which points take part is decided outside LM (see solve.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.depth import DepthLevel, sample_level
from gmac_graph.factors.common import pose_parts, relative_rotation, source_jacobian, target_jacobian
from gmac_graph.geometry import project, project_jacobian

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class DepthPairMeasurement:
    """What a pair factor binds: points of camera i, their frames, and per-point 1/sigma."""

    X_i: FloatArray  # (N, 3) metres, camera i axes
    frame: IntArray  # (N,) frame index into camera j's depth stack
    inv_sigma: FloatArray  # (N,) 1 / metres
    K_j: FloatArray  # (3, 3)
    depth_j: DepthLevel


@dataclass
class DepthResidual:
    r: FloatArray  # (N,) whitened
    valid: NDArray[np.bool_]  # (N,)
    raw_m: FloatArray  # (N,) p_z - D_j in metres (0 where invalid)
    J_i: FloatArray | None  # (N, 6)
    J_j: FloatArray | None  # (N, 6)


def depth_residual(
    R_ref_i: FloatArray,
    t_ref_i: FloatArray,
    R_ref_j: FloatArray,
    t_ref_j: FloatArray,
    m: DepthPairMeasurement,
    want_jacobians: bool,
) -> DepthResidual:
    """Whitened depth-consistency residuals of the points ``m.X_i`` seen from camera j, with
    Jacobians w.r.t. both poses' tangents ([rot, trans], right perturbation) when asked."""
    R_j_i, t_j_i = relative_rotation(R_ref_i, t_ref_i, R_ref_j, t_ref_j)
    p_j = m.X_i @ R_j_i.T + t_j_i
    front = p_j[:, 2] > 1e-3
    uv = project(m.K_j, p_j)
    s = sample_level(m.depth_j, m.frame, uv)
    valid = front & s.valid
    raw = np.where(valid, p_j[:, 2] - s.value, 0.0)
    r = raw * m.inv_sigma
    if not want_jacobians:
        return DepthResidual(r=r, valid=valid, raw_m=raw, J_i=None, J_j=None)
    # d raw / d p_j = e_z - grad D_j . d pi / d p
    P = project_jacobian(m.K_j, p_j)
    g_p = -np.einsum("nk,nkl->nl", s.grad, P)
    g_p[:, 2] += 1.0
    g_p *= (m.inv_sigma * valid)[:, None]
    g_X = g_p @ R_j_i
    J_i = source_jacobian(m.X_i, g_X)
    J_j = target_jacobian(p_j, g_p)
    return DepthResidual(r=r, valid=valid, raw_m=raw, J_i=J_i, J_j=J_j)


def _error(key_i: int, key_j: int, m: DepthPairMeasurement, this: gtsam.CustomFactor, values: gtsam.Values,
           H: list[FloatArray] | None) -> FloatArray:
    R_i, t_i = pose_parts(values, key_i)
    R_j, t_j = pose_parts(values, key_j)
    res = depth_residual(R_i, t_i, R_j, t_j, m, H is not None)
    if H is not None:
        assert res.J_i is not None and res.J_j is not None
        H[0] = res.J_i
        H[1] = res.J_j
    return res.r


def depth_pair_factor(
    key_i: int, key_j: int, m: DepthPairMeasurement, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """One ``CustomFactor`` carrying every point of the pair as one residual vector."""
    return gtsam.CustomFactor(noise, [key_i, key_j], partial(_error, key_i, key_j, m))
