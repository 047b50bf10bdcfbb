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

The depth-scale field (``SolveOptions.depth_field``): a sensor's scale error is not one number
but a smooth function of the pixel (structured-light and ToF "depth distortion": Herrera et al.
2012, the per-pixel multipliers of Teichman et al.'s CLAMS, 2013). Camera c's gain becomes
``g(u, v) = g0 + sum_k a_k b_k(u, v)`` over the :class:`FieldBasis` of a coarse control grid, its
coefficients a k-vector variable (:func:`field_key`, weak prior at 0), evaluated at each row's
source pixel and, for the target's frozen plane, at ``uv0`` (both fixed by the measurement, so
the field's Jacobian is the gain's times the basis row). Each basis function is centred (mean 0
over the pixels the camera samples), so the mean scale stays the gain's. The gauge: the field's
shape is not a gauge, since the other cameras see the same surface at other pixels of theirs
(only one common constant scale is unobservable, and the reference's gain holds it); the
reference camera's field is estimated too (measured: holding it at 0 pushed its own pattern onto
the other cameras, inward rig with every artefact 5.0 mm mean against 3.4 free).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache, partial
from typing import Any

import cv2
import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.factors.common import (
    Blocks,
    LastEvaluation,
    fill_blocks,
    pose_parts,
    source_blocks,
    values_at,
)
from gmac_graph.factors.photo import PhotoMeasurement, photo_residual
from gmac_graph.factors.plane import PlaneMeasurement, plane_residual_parts
from gmac_graph.options import NoiseOptions

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Gains = FloatArray  # (n, 2): per camera [gain, offset_m]


def gain_key(camera: int) -> int:
    """The ``[gain, offset_m]`` variable of camera ``camera``."""
    return int(gtsam.symbol("g", camera))


def is_gain_key(key: int) -> bool:
    return gtsam.Symbol(key).chr() == ord("g")


def field_key(camera: int) -> int:
    """The depth-scale field coefficients of camera ``camera`` (a k-vector, :class:`FieldBasis`)."""
    return int(gtsam.symbol("d", camera))


def is_field_key(key: int) -> bool:
    return gtsam.Symbol(key).chr() == ord("d")


@lru_cache(maxsize=32)
def _weights_1d(n_px: int, n_knots: int, interpolation: str) -> FloatArray:
    """(n_px, n_knots) weights of each knot's value at each pixel along one image axis: the
    rows of ``cv2.resize`` of the identity (knots at the centres of ``n_knots`` equal cells,
    ``"bilinear"`` or ``"cubic"`` (Keys' cubic convolution) interpolation, the edges replicated)."""
    flag = {"bilinear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}[interpolation]
    eye = np.eye(n_knots, dtype=np.float64)
    w: FloatArray = np.asarray(cv2.resize(eye, (n_knots, n_px), interpolation=flag), dtype=np.float64)
    return w


@dataclass(frozen=True)
class FieldBasis:
    """A camera's relative depth-scale field ``sum_k a_k b_k(u, v)`` (added to its gain): the
    separable interpolation of a coarse ``grid = (rows, cols)`` of values over its
    ``width x height`` image (knots at the centres of equal cells; ``interpolation`` bilinear or
    bicubic), each basis function less its mean over the image, so that the field's mean is the
    gain's (the grid's functions sum to 1: without the centring a constant field and the gain
    would be one direction)."""

    width: int
    height: int
    grid: tuple[int, int] = (5, 7)
    interpolation: str = "cubic"
    centre: FloatArray | None = field(default=None, compare=False)  # (size,) the means subtracted
    # (None: over the whole image; :meth:`centred_on` sets the means over the pixels the camera uses)

    @property
    def size(self) -> int:
        return self.grid[0] * self.grid[1]

    def raw(self, uv: FloatArray) -> FloatArray:
        """(N, size) uncentred basis values at pixels ``uv`` (N, 2), at the nearest pixel."""
        r, c = self.grid
        wx = _weights_1d(self.width, c, self.interpolation)
        wy = _weights_1d(self.height, r, self.interpolation)
        iu = np.clip(np.rint(uv[:, 0]), 0, self.width - 1).astype(np.int64)
        iv = np.clip(np.rint(uv[:, 1]), 0, self.height - 1).astype(np.int64)
        out: FloatArray = (wy[iv][:, :, None] * wx[iu][:, None, :]).reshape(len(uv), -1)
        return out

    def centred_on(self, uv: FloatArray) -> FieldBasis:
        """This basis centred on the pixels ``uv`` (N, 2) instead of the whole image."""
        return replace(self, centre=self.raw(uv).mean(axis=0)) if len(uv) else self

    def __call__(self, uv: FloatArray) -> FloatArray:
        """(N, size) basis values at pixels ``uv`` (N, 2), at the nearest pixel."""
        mean = self.centre
        if mean is None:
            r, c = self.grid
            wx = _weights_1d(self.width, c, self.interpolation)
            wy = _weights_1d(self.height, r, self.interpolation)
            mean = np.outer(wy.mean(axis=0), wx.mean(axis=0)).ravel()
        out: FloatArray = self.raw(uv) - mean
        return out


@dataclass(frozen=True)
class FieldRows:
    """The depth-scale fields a gained factor's rows read: per row the source camera's basis at
    the row's source pixel (``B_src`` (N, k)) and, for plane rows, the target's at ``uv0``
    (``B_tgt``); one field key (None: no variable) per source and the target's, and for a camera
    without a key its coefficients held as constants (``src_values``, ``tgt_value``; None: no
    field)."""

    src_keys: list[int | None]
    tgt_key: int | None
    B_src: FloatArray
    B_tgt: FloatArray | None
    src_values: list[FloatArray | None] | None = None
    tgt_value: FloatArray | None = None

    def deltas(self, values: gtsam.Values, source: IntArray) -> tuple[FloatArray, FloatArray | None]:
        """Each row's gain change from its source's field and (plane rows) its target's."""
        k = self.B_src.shape[1]
        zero = np.zeros(k)
        held = self.src_values or [None] * len(self.src_keys)
        A = np.stack(
            [
                np.asarray(values.atVector(key)) if key is not None else (zero if a is None else a)
                for key, a in zip(self.src_keys, held, strict=True)
            ]
        )
        dg_src: FloatArray = np.einsum("nk,nk->n", self.B_src, A[source])
        dg_tgt = None
        if self.B_tgt is not None:
            if self.tgt_key is not None:
                a_t = np.asarray(values.atVector(self.tgt_key))
            else:
                a_t = zero if self.tgt_value is None else self.tgt_value
            dg_tgt = self.B_tgt @ a_t
        return dg_src, dg_tgt

    @property
    def live(self) -> bool:
        """Whether any of its fields is a variable."""
        return self.tgt_key is not None or any(k is not None for k in self.src_keys)


def field_prior_factor(key: int, size: int, sigma: float) -> gtsam.PriorFactorVector:
    """The weak prior of a camera's field coefficients at 0."""
    return gtsam.PriorFactorVector(key, np.zeros(size), gtsam.noiseModel.Isotropic.Sigma(size, sigma))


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
    dg_src: FloatArray | None = None,
    dg_tgt: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray | None, FloatArray | None, FloatArray | None, FloatArray | None]:
    """The plane (``m`` a :class:`PlaneMeasurement`, ``gain_tgt`` the target's ``[g, o]``) or
    photometric residual (``gain_tgt`` None) under the cameras' depth gains: whitened rows (N,) and,
    when asked, J_source (N, 6), J_target (N, 6), J_gain_source (N, 2) (w.r.t. each row's own
    source's ``[g, o]``) and J_gain_target (N, 2) (None for photometric rows). ``dg_src`` and
    ``dg_tgt`` (N,), when given, add to each row's source and target gain: the depth-scale field
    at the row's pixel in either camera (:class:`FieldBasis`)."""
    g_i = gains_src[m.source, 0] if dg_src is None else gains_src[m.source, 0] + dg_src
    o_i = gains_src[m.source, 1]
    X_true = correct_points(m.X, g_i, o_i)
    if isinstance(m, PlaneMeasurement):
        assert gain_tgt is not None
        o_j = float(gain_tgt[1])
        g_j: Any = float(gain_tgt[0]) if dg_tgt is None else float(gain_tgt[0]) + dg_tgt
        grad = m.grad / (g_j if dg_tgt is None else g_j[:, None])
        mm: Any = replace(m, X=X_true, z0=(m.z0 - o_j) / g_j, grad=grad)
        r, J_s, J_t, plane_true = plane_residual_parts(sources, target, mm, want_jacobians)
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
        J_gt = np.stack(np.broadcast_arrays(plane_true / g_j * m.inv_sigma, m.inv_sigma / g_j), axis=1)
    return r, J_s, J_t, J_gs, J_gt


def _gained_error(
    key_j: int,
    source_keys: list[int],
    gain_src_keys: list[int | None],
    gain_tgt_key: int | None,
    m: PlaneMeasurement | PhotoMeasurement,
    blocks: Blocks,
    fields: FieldRows | None,
    last: LastEvaluation,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[FloatArray] | None,
) -> FloatArray:
    sources = [pose_parts(values, k) for k in source_keys]
    target = pose_parts(values, key_j)
    unit = np.array([1.0, 0.0])
    gains = np.stack(
        [unit if k is None else np.asarray(values.atVector(k), dtype=np.float64) for k in gain_src_keys]
    )
    g_t = unit if gain_tgt_key is None else np.asarray(values.atVector(gain_tgt_key), dtype=np.float64)
    dg_src = dg_tgt = None
    at = b""
    if fields is not None:
        dg_src, dg_tgt = fields.deltas(values, m.source)
    else:  # (with fields, every callback is evaluated: the solve's fields move at every step)
        at = values_at(*target, *(x for pose in sources for x in pose), gains, g_t)
        known = last.recall(at, H)
        if known is not None:
            return known
    r, J_s, J_t, J_gs, J_gt = gained_residual(sources, target, gains, g_t, m, H is not None, dg_src, dg_tgt)
    if H is None:
        return r if fields is not None else last.keep(at, r, None, None)
    assert J_s is not None and J_t is not None and J_gs is not None
    out: list[FloatArray] = [J_t] * len(H)
    fill_blocks(out, J_t, J_s, blocks)
    slot = 1 + len(source_keys)
    for rows, k in zip(blocks, gain_src_keys, strict=True):
        if k is not None:  # the source's own rows, zeros elsewhere
            block = np.zeros_like(J_gs)
            block[rows] = J_gs[rows]
            out[slot] = block
            slot += 1
    if gain_tgt_key is not None:
        assert J_gt is not None
        out[slot] = J_gt
        slot += 1
    if fields is not None:
        for rows, k in zip(blocks, fields.src_keys, strict=True):
            if k is not None:  # the source's own rows, zeros elsewhere
                block = np.zeros_like(fields.B_src)
                block[rows] = J_gs[rows, :1] * fields.B_src[rows]
                out[slot] = block
                slot += 1
        if fields.tgt_key is not None:
            assert J_gt is not None and fields.B_tgt is not None
            out[slot] = J_gt[:, :1] * fields.B_tgt
    if fields is not None:
        for k, block in enumerate(out):
            H[k] = block
        return r
    return last.keep(at, r, out, H)


def gained_factor(
    key_j: int,
    source_keys: list[int],
    gain_src_keys: list[int | None],
    gain_tgt_key: int | None,
    m: PlaneMeasurement | PhotoMeasurement,
    noise: gtsam.noiseModel.Base,
    fields: FieldRows | None = None,
) -> gtsam.CustomFactor:
    """One ``CustomFactor`` for every row landing in camera j under the depth gains. Keys: j's pose,
    the sources' poses, the sources' gains, then (plane rows) j's gain, then (with ``fields``) the
    sources' depth-scale fields and j's; a gain key None is a camera whose gain is held at 1 and
    offset at 0 (no variable), a field key None a camera without a field."""
    if len(gain_src_keys) != len(source_keys):
        raise ValueError("gained factor: expected one gain key (or None) per source")
    if fields is not None and len(fields.src_keys) != len(source_keys):
        raise ValueError("gained factor: expected one field key (or None) per source")
    gains = [k for k in gain_src_keys if k is not None]
    keys = [key_j, *source_keys, *gains] + ([] if gain_tgt_key is None else [gain_tgt_key])
    if fields is not None:
        keys += [k for k in fields.src_keys if k is not None]
        keys += [] if fields.tgt_key is None else [fields.tgt_key]
    if len(set(keys)) != len(keys):
        raise ValueError("gained factor: the pose, gain and field keys must be distinct")
    blocks = source_blocks(np.asarray(m.source), len(source_keys))  # once, not per linearization
    fn = partial(
        _gained_error,
        key_j,
        list(source_keys),
        list(gain_src_keys),
        gain_tgt_key,
        m,
        blocks,
        fields,
        LastEvaluation(),
    )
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
