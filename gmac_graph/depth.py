"""Depth maps: 16-bit PNG decoding, bilinear sampling with a validity mask, smoothed gradients.

A camera's depth over a batch is a :class:`DepthStack` of shape (F, H, W): one map per frame, in
metres, 0 where the sensor gave nothing. Pixel centres are at integer coordinates, so the value at
(u, v) blends the four pixels around it; a sample is valid only when all four are measured and no
depth jump crosses the cell (an occlusion edge is not a surface to interpolate across).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class DepthFormatError(ValueError):
    """A depth file that is not what the scene format promises."""


def read_depth_png(path: Path, depth_scale: float) -> FloatArray:
    """Decode a single-channel 16-bit PNG into metres (value / depth_scale; 0 stays 0)."""
    if not path.is_file():
        raise DepthFormatError(f"{path}: file not found (expected a 16-bit depth PNG)")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DepthFormatError(f"{path}: could not decode (expected a 16-bit single-channel PNG)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        chans = 1 if raw.ndim == 2 else raw.shape[2]
        raise DepthFormatError(
            f"{path}: expected a 16-bit single-channel PNG, got {raw.dtype} with {chans} channel(s)"
        )
    if not depth_scale > 0:
        raise DepthFormatError(f"depth_scale: expected a positive number, got {depth_scale}")
    return raw.astype(np.float64) / float(depth_scale)


def write_depth_png(path: Path, depth_m: FloatArray, depth_scale: float) -> None:
    """Encode metres as a 16-bit PNG (rounded; values beyond the range become 0 = no measurement)."""
    q = np.round(np.asarray(depth_m) * depth_scale)
    q[(q < 0) | (q > 65535) | ~np.isfinite(q)] = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), q.astype(np.uint16)):
        raise OSError(f"{path}: could not write depth PNG")


def jump_mask(depth: FloatArray, jump_rel: float, jump_abs: float) -> BoolArray:
    """Cells (H-1, W-1) whose four corner pixels are all valid and span no depth jump larger than
    ``jump_abs + jump_rel * z``. Works on (..., H, W) arrays."""
    d00 = depth[..., :-1, :-1]
    d01 = depth[..., :-1, 1:]
    d10 = depth[..., 1:, :-1]
    d11 = depth[..., 1:, 1:]
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    ok: BoolArray = (lo > 0) & ((hi - lo) <= jump_abs + jump_rel * lo)
    return ok


def smooth_depth(depth: FloatArray, sigma_px: float, jump_rel: float, jump_abs: float) -> FloatArray:
    """Edge-aware Gaussian smoothing of one (H, W) map: a normalized convolution over measured
    pixels that are not next to a depth jump, so the two sides of an occlusion edge never blend.
    Pixels that were invalid stay 0."""
    if sigma_px <= 0:
        return depth.copy()
    cells = jump_mask(depth, jump_rel, jump_abs)
    # a pixel is "interior" when every cell touching it is a clean cell
    interior = np.zeros(depth.shape, dtype=bool)
    interior[:-1, :-1] = cells
    interior[1:, 1:] &= cells
    interior[:-1, 1:] &= cells
    interior[1:, :-1] &= cells
    w = interior.astype(np.float64)
    ksize = int(2 * np.ceil(3 * sigma_px) + 1)
    num = cv2.GaussianBlur(depth * w, (ksize, ksize), sigma_px, borderType=cv2.BORDER_CONSTANT)
    den = cv2.GaussianBlur(w, (ksize, ksize), sigma_px, borderType=cv2.BORDER_CONSTANT)
    out = np.where(den > 0.2, num / np.maximum(den, 1e-12), depth)
    out[depth <= 0] = 0.0
    result: FloatArray = out
    return result


@dataclass
class DepthLevel:
    """One smoothing level of a camera's depth stack: what residuals read (``values``), what
    Jacobians read (``grad_values``) and where a bilinear sample is allowed (``cell_valid``)."""

    values: FloatArray  # (F, H, W)
    grad_values: FloatArray  # (F, H, W)
    cell_valid: BoolArray  # (F, H-1, W-1)


@dataclass
class DepthSample:
    """Bilinear samples at N query points."""

    value: FloatArray  # (N,)
    grad: FloatArray  # (N, 2): d value / d (u, v), from the level's gradient source
    valid: BoolArray  # (N,)


@dataclass
class DepthStack:
    """A camera's depth maps over the F frames of a batch, (F, H, W) in metres."""

    raw: FloatArray
    jump_rel: float = 0.04
    jump_abs: float = 0.01
    grad_sigma_px: float = 1.0
    _levels: dict[float, DepthLevel] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.raw.ndim != 3:
            raise ValueError(f"depth stack: expected shape (F, H, W), got {self.raw.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.raw.shape[1]), int(self.raw.shape[2])

    def level(self, sigma_px: float = 0.0) -> DepthLevel:
        """The stack smoothed at ``sigma_px`` (0: raw values, gradients from a ``grad_sigma_px``
        smoothed copy). Cached."""
        key = float(sigma_px)
        if key not in self._levels:
            if key <= 0:
                values = self.raw
                gsig = self.grad_sigma_px
                grad_values = np.stack([self._smooth(d, gsig) for d in self.raw]) if gsig > 0 else self.raw
            else:
                values = np.stack([self._smooth(d, key) for d in self.raw])
                grad_values = values
            cells = jump_mask(self.raw, self.jump_rel, self.jump_abs)
            self._levels[key] = DepthLevel(values=values, grad_values=grad_values, cell_valid=cells)
        return self._levels[key]

    def _smooth(self, depth: FloatArray, sigma: float) -> FloatArray:
        return smooth_depth(depth, sigma, self.jump_rel, self.jump_abs)

    def sample(self, frame: NDArray[np.int64], uv: FloatArray, sigma_px: float = 0.0) -> DepthSample:
        """Sample frames ``frame`` (N,) at pixels ``uv`` (N, 2) bilinearly."""
        lvl = self.level(sigma_px)
        return sample_level(lvl, frame, uv)


def sample_level(lvl: DepthLevel, frame: NDArray[np.int64], uv: FloatArray) -> DepthSample:
    """Bilinear sample of a :class:`DepthLevel`; invalid samples get value 0 and gradient 0."""
    _, H, W = lvl.values.shape
    u = uv[:, 0]
    v = uv[:, 1]
    finite = np.isfinite(u) & np.isfinite(v)
    u = np.where(finite, u, -1.0)
    v = np.where(finite, v, -1.0)
    c0f = np.floor(u)
    r0f = np.floor(v)
    inside = finite & (c0f >= 0) & (c0f < W - 1) & (r0f >= 0) & (r0f < H - 1)
    c0 = np.where(inside, c0f, 0).astype(np.int64)
    r0 = np.where(inside, r0f, 0).astype(np.int64)
    a = u - c0
    b = v - r0
    valid = inside & lvl.cell_valid[frame, r0, c0]
    D = lvl.values
    G = lvl.grad_values
    d00 = D[frame, r0, c0]
    d01 = D[frame, r0, c0 + 1]
    d10 = D[frame, r0 + 1, c0]
    d11 = D[frame, r0 + 1, c0 + 1]
    value = (1 - a) * (1 - b) * d00 + a * (1 - b) * d01 + (1 - a) * b * d10 + a * b * d11
    g00 = G[frame, r0, c0]
    g01 = G[frame, r0, c0 + 1]
    g10 = G[frame, r0 + 1, c0]
    g11 = G[frame, r0 + 1, c0 + 1]
    du = (1 - b) * (g01 - g00) + b * (g11 - g10)
    dv = (1 - a) * (g10 - g00) + a * (g11 - g01)
    valid &= value > 0
    value = np.where(valid, value, 0.0)
    grad = np.where(valid[:, None], np.stack([du, dv], axis=1), 0.0)
    return DepthSample(value=value, grad=grad, valid=valid)


def depth_gradient_magnitude(depth: FloatArray) -> FloatArray:
    """|grad z| / z of a (H, W) map (relative slope per pixel), 0 where depth is missing."""
    gx = cv2.Sobel(depth, cv2.CV_64F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(depth, cv2.CV_64F, 0, 1, ksize=3) / 8.0
    mag = np.sqrt(gx**2 + gy**2) / np.maximum(depth, 1e-6)
    mag[depth <= 0] = 0.0
    out: FloatArray = mag
    return out
