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


@dataclass(frozen=True)
class BandImages:
    """One camera's band-passed frames and their gradients, each (F, H, W) float32."""

    value: F32Array
    grad_u: F32Array
    grad_v: F32Array


def band_pass(images: list[NDArray[np.uint8]], band: tuple[float, float] = BAND_FINE) -> BandImages:
    """Difference of Gaussians (sigmas ``band`` in pixels) of each BGR (or grey) image, divided by
    its robust spread (1.4826 MAD), with central-difference gradients."""
    value = band_values(images, band)
    grad_u = np.empty_like(value)
    grad_v = np.empty_like(value)
    # written in place: image-sized temporaries cost more than the arithmetic
    grad_u[:, :, 0] = grad_u[:, :, -1] = 0.0
    grad_v[:, 0, :] = grad_v[:, -1, :] = 0.0
    inner_u, inner_v = grad_u[:, :, 1:-1], grad_v[:, 1:-1, :]
    np.subtract(value[:, :, 2:], value[:, :, :-2], out=inner_u)
    np.subtract(value[:, 2:, :], value[:, :-2, :], out=inner_v)
    inner_u *= 0.5
    inner_v *= 0.5
    return BandImages(value=value, grad_u=grad_u, grad_v=grad_v)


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
    """Gaussian blur; wide kernels run at half resolution (pyrDown carries a sigma of about 1 px)
    and are upsampled bilinearly, a quarter of the cost for the same low-pass."""
    if sigma <= 6.0:
        return np.asarray(cv2.GaussianBlur(g, (0, 0), sigma), dtype=np.float32)
    half = cv2.pyrDown(g)
    blurred = cv2.GaussianBlur(half, (0, 0), float(np.sqrt(sigma**2 - 1.0) / 2.0))
    return np.asarray(
        cv2.resize(blurred, (g.shape[1], g.shape[0]), interpolation=cv2.INTER_LINEAR), dtype=np.float32
    )


def bilinear(img: F32Array, frame: IntArray, uv: FloatArray) -> FloatArray:
    """``img[frame]`` (F, H, W) sampled bilinearly at ``uv`` (N, 2), clamped to the image."""
    return bilinear_many((img,), frame, uv)[0]


def bilinear_many(imgs: tuple[F32Array, ...], frame: IntArray, uv: FloatArray) -> list[FloatArray]:
    """Each of ``imgs`` (same shape (F, H, W)) sampled bilinearly at ``uv`` (N, 2) as :func:`bilinear`
    does, the pixel indices and weights computed once for all of them."""
    _, H, W = imgs[0].shape
    u = np.clip(uv[:, 0], 0.0, W - 1.001)
    v = np.clip(uv[:, 1], 0.0, H - 1.001)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    du, dv = u - u0, v - v0
    base = (frame * H + v0) * W + u0
    corners = (base, base + 1, base + W, base + (W + 1))
    ru, rv = 1 - du, 1 - dv
    out: list[FloatArray] = []
    for img in imgs:
        flat = img.reshape(-1)  # a view: gather first, then widen only the gathered values
        a, b, c, d = (flat[k].astype(np.float64) for k in corners)
        out.append((a * ru + b * du) * rv + (c * ru + d * du) * dv)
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
    i0, g_u, g_v = bilinear_many((band_j.value, band_j.grad_u, band_j.grad_v), frame, uv0)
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
