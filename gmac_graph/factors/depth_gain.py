"""Each camera's depth gain and offset as variables of the graph (issue 20).

A depth sensor measures ``D_meas = g D_true + o`` (gain ``g``, offset ``o`` in metres, per camera):
structured-light and ToF sensors are off by tenths of a percent to a percent in scale. Camera c's
``[g, o]`` is a 2-vector variable (:func:`gain_key`); the grouped plane factor
(:mod:`gmac_graph.factors.plane`) takes it where its rows read depth (the photometric factor can,
:func:`gained_residual`, but the solve gives its rows the points at the estimate's gains instead:
with gains on photometric rows, the gains fitted the images' view-dependent residuals): a source
point ``X_i`` (measured at depth ``z`` along its ray ``X_i / z``) becomes

    X_i(g_i, o_i) = (z - o_i) / g_i * X_i / z,

and the target's frozen plane (depth rows only) ``z0 + grad . (uv - uv0)`` becomes
``(z0 + grad . (uv - uv0) - o_j) / g_j``. The rows stay what was measured; the factor applies the
gains, so the stream's stored rows replay under any gain. The pose Jacobians are the wrapped
factor's; the gains' follow from its source Jacobian's translation block, which is ``dr / dX_i``.

The gauge: all gains and all translations scaled together fit the depth and the images equally
well, so one common scale is not observable; and where the cameras look the same way (a forward
bar) a common offset is nearly a common scale too. The reference camera's depth is the gauge: its
gain held at 1 and its offset at 0 (tight priors), so the rig's translations are in the reference
sensor's metres and every other camera's gain and offset are relative to it (measured: with the
reference's offset free, a bar rig's offsets all drifted to -3 mm and its translations by 1 mm).
Each other gain has a weak prior at 1, each other offset a weak prior at 0.
"""

from __future__ import annotations

from dataclasses import replace
from functools import partial
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.factors.common import Blocks, fill_blocks, grouped_points, pose_parts, source_blocks
from gmac_graph.factors.photo import PhotoMeasurement, photo_residual
from gmac_graph.factors.plane import PlaneMeasurement, plane_residual
from gmac_graph.geometry import project
from gmac_graph.options import NoiseOptions

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Gains = FloatArray  # (n, 2): per camera [gain, offset_m]


def gain_key(camera: int) -> int:
    """The ``[gain, offset_m]`` variable of camera ``camera``."""
    return int(gtsam.symbol("g", camera))


def is_gain_key(key: int) -> bool:
    return gtsam.Symbol(key).chr() == ord("g")


def correct_points(X: FloatArray, gain: FloatArray, offset: FloatArray) -> FloatArray:
    """Measured points ``X`` (N, 3) of depth ``z = X[:, 2]`` moved along their rays to the depth
    ``(z - offset) / gain`` (``gain``, ``offset`` per row (N,))."""
    scale = (X[:, 2] - offset) / (gain * X[:, 2])
    out: FloatArray = X * scale[:, None]
    return out


def gained_residual(
    sources: list[tuple[FloatArray, FloatArray]],
    target: tuple[FloatArray, FloatArray],
    gains_src: FloatArray,
    gain_tgt: FloatArray | None,
    m: PlaneMeasurement | PhotoMeasurement,
    want_jacobians: bool,
) -> tuple[FloatArray, FloatArray | None, FloatArray | None, FloatArray | None, FloatArray | None]:
    """The plane (``m`` a :class:`PlaneMeasurement`, ``gain_tgt`` the target's ``[g, o]``) or
    photometric residual (``gain_tgt`` None) under the cameras' depth gains: whitened rows (N,) and,
    when asked, J_source (N, 6), J_target (N, 6), J_gain_source (N, 2) (w.r.t. each row's own
    source's ``[g, o]``) and J_gain_target (N, 2) (None for photometric rows)."""
    g_i = gains_src[m.source, 0]
    o_i = gains_src[m.source, 1]
    X_true = correct_points(m.X, g_i, o_i)
    if isinstance(m, PlaneMeasurement):
        assert gain_tgt is not None
        g_j, o_j = float(gain_tgt[0]), float(gain_tgt[1])
        mm: Any = replace(m, X=X_true, z0=(m.z0 - o_j) / g_j, grad=m.grad / g_j)
        r, J_s, J_t = plane_residual(sources, target, mm, want_jacobians)
    else:
        mm = replace(m, X=X_true)
        r, J_s, J_t = photo_residual(sources, target, mm, want_jacobians)
    if not want_jacobians:
        return r, None, None, None, None
    assert J_s is not None
    dr_dX = J_s[:, 3:]  # the translation block of a source Jacobian is dr / dX_i
    ray = m.X / m.X[:, 2:3]
    J_gs = np.stack(
        [-np.einsum("nk,nk->n", dr_dX, X_true) / g_i, -np.einsum("nk,nk->n", dr_dX, ray) / g_i], axis=1
    )
    J_gt = None
    if isinstance(m, PlaneMeasurement):
        _Rn, p_j = grouped_points(sources, target, mm)
        plane_true = mm.z0 + np.einsum("nk,nk->n", mm.grad, project(m.K_j, p_j) - m.uv0)
        J_gt = np.stack([plane_true / g_j * m.inv_sigma, m.inv_sigma / g_j], axis=1)
    return r, J_s, J_t, J_gs, J_gt


def _gained_error(
    key_j: int,
    source_keys: list[int],
    gain_src_keys: list[int | None],
    gain_tgt_key: int | None,
    m: PlaneMeasurement | PhotoMeasurement,
    blocks: Blocks,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[FloatArray] | None,
) -> FloatArray:
    sources = [pose_parts(values, k) for k in source_keys]
    unit = np.array([1.0, 0.0])
    gains = np.stack(
        [unit if k is None else np.asarray(values.atVector(k), dtype=np.float64) for k in gain_src_keys]
    )
    g_t = unit if gain_tgt_key is None else np.asarray(values.atVector(gain_tgt_key), dtype=np.float64)
    r, J_s, J_t, J_gs, J_gt = gained_residual(
        sources, pose_parts(values, key_j), gains, g_t, m, H is not None
    )
    if H is not None:
        assert J_s is not None and J_t is not None and J_gs is not None
        fill_blocks(H, J_t, J_s, blocks)
        slot = 1 + len(source_keys)
        for rows, k in zip(blocks, gain_src_keys, strict=True):
            if k is not None:  # the source's own rows, zeros elsewhere
                block = np.zeros_like(J_gs)
                block[rows] = J_gs[rows]
                H[slot] = block
                slot += 1
        if gain_tgt_key is not None:
            assert J_gt is not None
            H[slot] = J_gt
    return r


def gained_factor(
    key_j: int,
    source_keys: list[int],
    gain_src_keys: list[int | None],
    gain_tgt_key: int | None,
    m: PlaneMeasurement | PhotoMeasurement,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """One ``CustomFactor`` for every row landing in camera j under the depth gains. Keys: j's pose,
    the sources' poses, the sources' gains, then (plane rows) j's gain; a gain key None is a camera
    whose gain is held at 1 and offset at 0 (no variable)."""
    if len(gain_src_keys) != len(source_keys):
        raise ValueError("gained factor: expected one gain key (or None) per source")
    gains = [k for k in gain_src_keys if k is not None]
    keys = [key_j, *source_keys, *gains] + ([] if gain_tgt_key is None else [gain_tgt_key])
    if len(set(keys)) != len(keys):
        raise ValueError("gained factor: the pose and gain keys must be distinct")
    blocks = source_blocks(np.asarray(m.source), len(source_keys))  # once, not per linearization
    fn = partial(_gained_error, key_j, list(source_keys), list(gain_src_keys), gain_tgt_key, m, blocks)
    return gtsam.CustomFactor(noise, keys, fn)


def gain_prior_factor(
    key: int, noise: NoiseOptions, free_gain: bool, free_offset: bool
) -> gtsam.PriorFactorVector:
    """The prior at gain 1 and offset 0: weak on what is estimated, tight on what is held (the
    reference camera's gain and offset: the gauge)."""
    sigmas = np.array(
        [
            noise.depth_gain_sigma if free_gain else noise.gauge_sigma,
            noise.depth_offset_sigma_m if free_offset else noise.gauge_sigma,
        ]
    )
    return gtsam.PriorFactorVector(key, np.array([1.0, 0.0]), gtsam.noiseModel.Diagonal.Sigmas(sigmas))


def gain_sigmas(cov: FloatArray) -> tuple[float, float]:
    """1-sigma of the gain and of the offset (m) of a 2x2 covariance."""
    if not np.all(np.isfinite(cov)):
        return float("nan"), float("nan")
    return float(np.sqrt(max(cov[0, 0], 0.0))), float(np.sqrt(max(cov[1, 1], 0.0)))
