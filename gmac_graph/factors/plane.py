"""The depth-reprojection factor with each target depth frozen as a local tangent plane.

The stream engine associates a batch once, at the current estimate: every point ``X`` of a source
camera i lands at ``uv0`` in the target camera j, where j's depth is fitted by a plane over a small
window, ``D_j(uv) ~ z0 + g . (uv - uv0)``. The residual is the pair factor's (paper eq. 6-7),

    p_j = T_ref_j^-1 T_ref_i X,   r = (p_z - z0 - g . (pi_j(p_j) - uv0)) / sigma,

with that plane in place of the depth lookup. Near the association point the two agree to first
order; the plane needs no depth map, so a batch's measurements are a few numbers per point (which
is what the engine stores and replays) and the factor is smooth (no masked rows).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.factors.common import grouped_factor, grouped_points, source_jacobian, target_jacobian
from gmac_graph.geometry import project, project_pullback

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class PlaneMeasurement:
    """Every point that lands in target camera j, from one or more source cameras."""

    X: FloatArray  # (N, 3) each point in its own source camera's axes (metres)
    source: IntArray  # (N,) index into the factor's source keys
    uv0: FloatArray  # (N, 2) where the point landed in j at association
    z0: FloatArray  # (N,) j's fitted depth at uv0 (metres)
    grad: FloatArray  # (N, 2) the fitted plane's slope, metres per pixel (du, dv)
    inv_sigma: FloatArray  # (N,) 1 / metres
    K_j: FloatArray  # (3, 3)


def plane_residual(
    sources: list[tuple[FloatArray, FloatArray]],
    target: tuple[FloatArray, FloatArray],
    m: PlaneMeasurement,
    want_jacobians: bool,
) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """Whitened residuals (N,) and, when asked, (J_source (N, 6) w.r.t. each row's own source,
    J_target (N, 6)); tangents [rot, trans], right perturbation."""
    r, J_s, J_t, _plane = plane_residual_parts(sources, target, m, want_jacobians)
    return r, J_s, J_t


def plane_residual_parts(
    sources: list[tuple[FloatArray, FloatArray]],
    target: tuple[FloatArray, FloatArray],
    m: PlaneMeasurement,
    want_jacobians: bool,
) -> tuple[FloatArray, FloatArray | None, FloatArray | None, FloatArray]:
    """:func:`plane_residual` and the plane's depth where each point lands, ``z0 + g . (pi_j(p_j)
    - uv0)`` (N,) (what the depth gains' Jacobian needs too)."""
    rot, p_j = grouped_points(sources, target, m)
    uv = project(m.K_j, p_j)
    plane = m.z0 + np.einsum("nk,nk->n", m.grad, uv - m.uv0)
    r = (p_j[:, 2] - plane) * m.inv_sigma
    if not want_jacobians:
        return r, None, None, plane
    g_p = -project_pullback(m.K_j, p_j, m.grad)
    g_p[:, 2] += 1.0
    g_p *= m.inv_sigma[:, None]
    g_X = rot.pull(g_p)
    return r, source_jacobian(m.X, g_X), target_jacobian(p_j, g_p), plane


def plane_factor(
    key_j: int, source_keys: list[int], m: PlaneMeasurement, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """One ``CustomFactor`` for every point landing in camera j (keys: j, then the sources)."""
    return grouped_factor(plane_residual, key_j, source_keys, m, noise)
