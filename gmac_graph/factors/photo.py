"""The photometric factor: band-passed intensity of a source camera's point against the target
camera's image where the point lands, in the frozen form of :mod:`gmac_graph.measure.photometric`:

    p_j = T_ref_j^-1 T_ref_i X,   r = (d0 + g . (pi_j(p_j) - uv0)) * w,

``d0`` the intensity difference at association, ``g`` the target image's gradient there. Like the
plane factor it has no masked rows (validity was decided at association), so LM's cost is smooth.
One factor per target camera carries every source's points (keys: the target, then the sources).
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
class PhotoMeasurement:
    """Every photometric row that lands in target camera j, from one or more source cameras."""

    X: FloatArray  # (N, 3) each point in its own source camera's axes (metres)
    source: IntArray  # (N,) index into the factor's source keys
    uv0: FloatArray  # (N, 2) where the point landed in j at association
    d0: FloatArray  # (N,) j's intensity there minus the source's (band-passed units)
    grad: FloatArray  # (N, 2) j's band-passed gradient at uv0, per pixel (du, dv)
    inv_sigma: FloatArray  # (N,)
    K_j: FloatArray  # (3, 3)


def photo_residual(
    sources: list[tuple[FloatArray, FloatArray]],
    target: tuple[FloatArray, FloatArray],
    m: PhotoMeasurement,
    want_jacobians: bool,
) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """Whitened residuals (N,) and, when asked, (J_source (N, 6) w.r.t. each row's own source,
    J_target (N, 6)); tangents [rot, trans], right perturbation ``T_ref_c Exp(xi)``."""
    rot, p_j = grouped_points(sources, target, m)
    uv = project(m.K_j, p_j)
    r = (m.d0 + np.einsum("nk,nk->n", m.grad, uv - m.uv0)) * m.inv_sigma
    if not want_jacobians:
        return r, None, None
    g_p = project_pullback(m.K_j, p_j, m.grad) * m.inv_sigma[:, None]
    g_X = rot.pull(g_p)
    return r, source_jacobian(m.X, g_X), target_jacobian(p_j, g_p)


def photo_factor(
    key_j: int, source_keys: list[int], m: PhotoMeasurement, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """One ``CustomFactor`` for every photometric row landing in camera j."""
    return grouped_factor(photo_residual, key_j, source_keys, m, noise)
