"""Band-passed intensity: the photometric channel of the measurement model (beyond the paper).

Depth alone leaves directions free that planar, low-texture geometry does not pin (sliding along a
wall, a floor); the texture on those surfaces does. What coloured ICP and direct methods add, here
in the same frozen form as the depth planes: at association, camera j's band-passed image around
the pixel where a point of camera i lands is linearized, ``I_j(uv) ~ I0 + g . (uv - uv0)``, and the
residual compares it with camera i's band-passed intensity at the point, mapped through a per-pair
gain and offset (so exposure and white balance differences between cameras do not matter).

Band-passing (a difference of Gaussians, normalized by its robust spread) removes shading and the
sensor's DC level, and keeps the scale of texture at which the linearization holds over a few
pixels. A coarse band serves early (the pose still several pixels off), a fine one at the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import project
from gmac_graph.measure.planes import PairPoints, SourcePoints

FloatArray = NDArray[np.float64]
F32Array = NDArray[np.float32]
IntArray = NDArray[np.int64]

BAND_FINE: tuple[float, float] = (1.0, 4.0)
BAND_COARSE: tuple[float, float] = (2.0, 8.0)
PYRAMID_SIGMA = 4.0  # blurs from this wide up to PYRAMID_MAX_SIGMA run on the pyramid (:func:`_blur`)
PYRAMID_MAX_SIGMA = 6.0  # ... wider ones keep the older half-resolution form


@dataclass(frozen=True)
class BandImages:
    """One camera's band-passed frames, (F, H, W) float32; their gradients are sampled where they
    are needed (:meth:`sample`), not stored as images."""

    value: F32Array

    def sample(self, frame: IntArray, uv: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The band-passed value at ``uv`` (N, 2) of ``frame`` (N,), bilinear, and its
        central-difference gradients: half the difference of the bilinear values one pixel
        either side, which is the bilinear interpolation of the central-difference images
        (bilinear weights do not depend on the shift), to rounding, away from the outermost
        pixel of the image (where the samples clamp)."""
        n = len(uv)
        shifts = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        at = (uv[None, :, :] + shifts[:, None, :]).reshape(-1, 2)
        v = bilinear(self.value, np.tile(frame, 5), at)
        return v[:n], 0.5 * (v[n : 2 * n] - v[2 * n : 3 * n]), 0.5 * (v[3 * n : 4 * n] - v[4 * n :])


def band_pass(images: list[NDArray[np.uint8]], band: tuple[float, float] = BAND_FINE) -> BandImages:
    """Difference of Gaussians (sigmas ``band`` in pixels) of each BGR (or grey) image, divided by
    its robust spread (1.4826 MAD), its gradients sampled on demand (:meth:`BandImages.sample`)."""
    return BandImages(value=band_values(images, band))


def band_values(images: list[NDArray[np.uint8]], band: tuple[float, float] = BAND_FINE) -> F32Array:
    """The band-passed frames of :func:`band_pass` alone, (F, H, W) float32, without gradients
    (what a correlation needs)."""
    out = None
    for f, im in enumerate(images):
        grey = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im
        g = grey.astype(np.float32) / 255.0
        dog = _blur(g, band[0]) - _blur(g, band[1])
        # the spread from a subsample: a full-image median costs more than the blur
        sub = np.ascontiguousarray(dog[::4, ::4]).reshape(-1)
        sub -= _median(sub)
        spread = 1.4826 * _median(np.abs(sub, out=sub))
        dog /= max(spread, 1e-4)
        if out is None:
            out = np.empty((len(images), *dog.shape), dtype=np.float32)
        out[f] = dog
    if out is None:
        return np.zeros((0, 0, 0), dtype=np.float32)
    return out


def _blur(g: F32Array, sigma: float) -> F32Array:
    """Gaussian blur. From ``PYRAMID_SIGMA`` to ``PYRAMID_MAX_SIGMA`` (4-6 px: the fine band's wide
    blur, the verdict's) at half resolution: ``pyrDown`` (its 5-tap kernel a variance of 1 px^2),
    the blur at half resolution, ``pyrUp`` back onto the same pixel grid (another 1 px^2), the
    three variances adding to ``sigma^2``, on the image padded by reflection as the
    full-resolution blur's border is (about 3 sigma, even), so that the half-resolution grid's own
    borders, a pixel off the
    image's at its right and bottom edges, stay outside it (unpadded, the last rows differed by 9 %
    of the band's spread and the stream's errors grew by 4 % a camera). Against the
    full-resolution blur on the generator's 640x480 images: 0.06 % (sigma 4) and 0.02 % (sigma 6)
    of the band's spread rms, under 0.7 % anywhere, at a third to a quarter of its CPU.

    Wider blurs (the coarse band's 12 px) keep their older half-resolution form, upsampled by a
    resize whose grid is half a pixel off pyrDown's: its band is a little asymmetric (3.7 % of its
    spread from the symmetric one), the same in every camera, and TUM's coarse stage was measured
    with it (the symmetric form moved seg_b's solve to 9.11 mm of depth disagreement from 6.86 and
    37.9 mm from the mocap from 34.3; docs/benchmarks.md)."""
    if sigma < PYRAMID_SIGMA:
        return np.asarray(cv2.GaussianBlur(g, (0, 0), sigma), dtype=np.float32)
    if sigma > PYRAMID_MAX_SIGMA:
        half = cv2.pyrDown(g)
        blurred = cv2.GaussianBlur(half, (0, 0), float(np.sqrt(sigma**2 - 1.0) / 2.0))
        return np.asarray(
            cv2.resize(blurred, (g.shape[1], g.shape[0]), interpolation=cv2.INTER_LINEAR), dtype=np.float32
        )
    pad = 2 * int(np.ceil(1.5 * sigma))
    H, W = g.shape
    padded = cv2.copyMakeBorder(g, pad, pad, pad, pad, cv2.BORDER_REFLECT_101)
    half = cv2.pyrDown(padded)
    blurred = cv2.GaussianBlur(half, (0, 0), float(np.sqrt(sigma**2 - 2.0) / 2.0))
    full = cv2.pyrUp(blurred, dstsize=(padded.shape[1], padded.shape[0]))
    return np.ascontiguousarray(full[pad : pad + H, pad : pad + W], dtype=np.float32)


def bilinear(img: F32Array, frame: IntArray, uv: FloatArray) -> FloatArray:
    """``img[frame]`` (F, H, W) sampled bilinearly at ``uv`` (N, 2), clamped to the image."""
    _, H, W = img.shape
    u = np.clip(uv[:, 0], 0.0, W - 1.001)
    v = np.clip(uv[:, 1], 0.0, H - 1.001)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    du, dv = u - u0, v - v0
    base = (frame * H + v0) * W + u0
    flat = img.reshape(-1)  # a view: gather first, then widen only the gathered values
    a, b, c, d = (flat[k].astype(np.float64) for k in (base, base + 1, base + W, base + (W + 1)))
    ru, rv = 1 - du, 1 - dv
    out: FloatArray = (a * ru + b * du) * rv + (c * ru + d * du) * dv
    return out


def _median(x: FloatArray) -> float:
    """``np.median`` of a non-empty 1-D array, without its general-purpose overhead."""
    n = len(x)
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    part = np.partition(x, [h - 1, h])
    return float((part[h - 1] + part[h]) / 2.0)


def _quantile(x: FloatArray, q: float) -> float:
    """``np.quantile(x, q)`` (its default, linear method) of a non-empty 1-D array."""
    n = len(x)
    virtual = n * q + (1.0 + q * (1.0 - 1.0 - 1.0)) - 1.0  # numpy's virtual index, alpha = beta = 1
    lo = int(np.floor(virtual))
    if lo < 0:
        return float(np.min(x))
    if lo >= n - 1:
        return float(np.max(x))
    gamma = virtual - lo
    part = np.partition(x, [lo, lo + 1])
    a, b = float(part[lo]), float(part[lo + 1])
    return b - (b - a) * (1.0 - gamma) if gamma >= 0.5 else a + (b - a) * gamma


def _line_fit(x: FloatArray, y: FloatArray) -> tuple[float, float]:
    """Least-squares ``y ~ gain * x + offset``."""
    xm, ym = float(x.mean()), float(y.mean())
    dx = x - xm
    sxx = float(dx @ dx)
    if sxx <= 0.0:  # a constant x: the minimum-norm solution, as lstsq gives
        sol, *_ = np.linalg.lstsq(np.stack([x, np.ones(len(x))], axis=1), y, rcond=None)
        return float(sol[0]), float(sol[1])
    gain = float(dx @ (y - ym)) / sxx
    return gain, ym - gain * xm


@dataclass(frozen=True)
class PhotoPoints:
    """A pair's photometric rows at one estimate: the residual is
    ``(d0 + grad . (pi_j(p_j) - uv0)) * inv_sigma`` with ``d0 = I0 - c`` (j's band-passed intensity
    at ``uv0`` minus i's, mapped by the pair's gain and offset)."""

    X: FloatArray  # (M, 3) in i's axes
    uv0: FloatArray  # (M, 2)
    d0: FloatArray  # (M,)
    grad: FloatArray  # (M, 2) of j's band-passed image at uv0, per pixel
    inv_sigma: FloatArray  # (M,)
    gain: float
    offset: float


def associate_photo(
    src: SourcePoints,
    pts: PairPoints,
    band_i: BandImages,
    band_j: BandImages,
    T_j_i: FloatArray,
    K_j: FloatArray,
    sigma_floor: float,
    min_points: int,
) -> PhotoPoints | None:
    """Photometric rows for the depth-consistent points ``pts`` of pair (i, j) at ``T_j_i``."""
    if len(pts.X) < min_points:
        return None
    frame = src.frame[pts.index]
    uv_i = src.uv[pts.index]
    c_i = bilinear(band_i.value, frame, uv_i)
    p = pts.X @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    uv0 = project(K_j, p)
    i0, g_u, g_v = band_j.sample(frame, uv0)
    grad = np.stack([g_u, g_v], axis=1)
    # the pair's gain and offset (i ~ gain * j + offset), from the central 80 % of the points
    gain, offset = 1.0, 0.0
    for _ in range(2):
        e = c_i - (gain * i0 + offset)
        dev = np.abs(e - _median(e))
        keep = dev <= _quantile(dev, 0.8)
        if keep.sum() < min_points:
            return None
        g, o = _line_fit(i0[keep], c_i[keep])
        gain = float(np.clip(g, 0.3, 3.0))
        offset = o
    c = (c_i - offset) / gain
    d0 = i0 - c
    spread = 1.4826 * _median(np.abs(d0 - _median(d0)))
    sigma = max(spread, sigma_floor)
    return PhotoPoints(
        X=pts.X,
        uv0=uv0,
        d0=d0,
        grad=grad,
        inv_sigma=np.full(len(d0), 1.0 / sigma),
        gain=gain,
        offset=offset,
    )
