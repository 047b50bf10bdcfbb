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
from gmac_graph.factors.common import (
    fill_grouped,
    pair_factor,
    pose_parts,
    relative_rotation,
    source_jacobian,
    target_jacobian,
)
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
    uv_j: FloatArray  # (N, 2) where the points land in camera j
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
    uv_j = project(m.K_j, p_j)
    s = sample_level(m.depth_j, m.frame, uv_j, want_jacobians)
    valid = front & s.valid
    raw = np.where(valid, p_j[:, 2] - s.value, 0.0)
    r = raw * m.inv_sigma
    if not want_jacobians:
        return DepthResidual(r=r, valid=valid, raw_m=raw, uv_j=uv_j, J_i=None, J_j=None)
    # d raw / d p_j = e_z - grad D_j . d pi / d p
    P = project_jacobian(m.K_j, p_j)
    g_p = -np.einsum("nk,nkl->nl", s.grad, P)
    g_p[:, 2] += 1.0
    g_p *= (m.inv_sigma * valid)[:, None]
    g_X = g_p @ R_j_i
    J_i = source_jacobian(m.X_i, g_X)
    J_j = target_jacobian(p_j, g_p)
    return DepthResidual(r=r, valid=valid, raw_m=raw, uv_j=uv_j, J_i=J_i, J_j=J_j)


def depth_pair_factor(
    key_i: int, key_j: int, m: DepthPairMeasurement, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """One ``CustomFactor`` carrying every point of the pair as one residual vector."""
    return pair_factor(depth_residual, key_i, key_j, m, noise)


@dataclass(frozen=True)
class DepthTargetMeasurement:
    """Every pair (i, j) that shares the target camera j, concatenated so that one lookup in j's
    depth serves them all: ``source[n]`` says which entry of the factor's source keys point n
    came from."""

    X: FloatArray  # (N, 3) points, each in its own source camera's axes
    source: IntArray  # (N,) index into the factor's source keys
    frame: IntArray  # (N,)
    inv_sigma: FloatArray  # (N,)
    K_j: FloatArray
    depth_j: DepthLevel

    @staticmethod
    def concat(parts: list[DepthPairMeasurement]) -> DepthTargetMeasurement:
        return DepthTargetMeasurement(
            X=np.concatenate([p.X_i for p in parts]),
            source=np.concatenate([np.full(len(p.X_i), n, dtype=np.int64) for n, p in enumerate(parts)]),
            frame=np.concatenate([p.frame for p in parts]),
            inv_sigma=np.concatenate([p.inv_sigma for p in parts]),
            K_j=parts[0].K_j,
            depth_j=parts[0].depth_j,
        )


def depth_target_residual(
    sources: list[tuple[FloatArray, FloatArray]],
    target: tuple[FloatArray, FloatArray],
    m: DepthTargetMeasurement,
    want_jacobians: bool,
) -> tuple[FloatArray, NDArray[np.bool_], FloatArray | None, FloatArray | None]:
    """The pair residual of :func:`depth_residual` for many sources at once. Returns
    (r (N,), valid (N,), J_source (N, 6) w.r.t. each row's own source, J_target (N, 6))."""
    R_j, t_j = target
    R_ji = np.stack([R_j.T @ R_i for R_i, _ in sources])  # (S, 3, 3)
    t_ji = np.stack([R_j.T @ (t_i - t_j) for _, t_i in sources])  # (S, 3)
    Rn = R_ji[m.source]
    p_j = np.einsum("nab,nb->na", Rn, m.X) + t_ji[m.source]
    front = p_j[:, 2] > 1e-3
    s = sample_level(m.depth_j, m.frame, project(m.K_j, p_j), want_jacobians)
    valid = front & s.valid
    r = np.where(valid, p_j[:, 2] - s.value, 0.0) * m.inv_sigma
    if not want_jacobians:
        return r, valid, None, None
    P = project_jacobian(m.K_j, p_j)
    g_p = -np.einsum("nk,nkl->nl", s.grad, P)
    g_p[:, 2] += 1.0
    g_p *= (m.inv_sigma * valid)[:, None]
    g_X = np.einsum("na,nab->nb", g_p, Rn)
    return r, valid, source_jacobian(m.X, g_X), target_jacobian(p_j, g_p)


def _target_error(
    key_j: int,
    source_keys: list[int],
    m: DepthTargetMeasurement,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[FloatArray] | None,
) -> FloatArray:
    sources = [pose_parts(values, k) for k in source_keys]
    r, _valid, J_s, J_t = depth_target_residual(sources, pose_parts(values, key_j), m, H is not None)
    if H is not None:
        assert J_s is not None and J_t is not None
        fill_grouped(H, J_t, J_s, m.source, len(source_keys))
    return r


def depth_target_factor(
    key_j: int, source_keys: list[int], m: DepthTargetMeasurement, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """One ``CustomFactor`` for every pair into camera j (keys: j, then the sources): the same
    residuals as the pair factors, with one depth lookup instead of one per pair."""
    return gtsam.CustomFactor(
        noise, [key_j, *source_keys], partial(_target_error, key_j, list(source_keys), m)
    )
