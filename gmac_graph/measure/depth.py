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
    """Edge-preserving smoothing of one (H, W) map: a bilateral filter with spatial sigma
    ``sigma_px`` and a range sigma of ``jump_abs + jump_rel * median depth`` (metres), so the two
    sides of an occlusion edge do not blend (a plain Gaussian, even one that skips the jump
    pixels, pulls each side towards the other and biases the poses). Invalid pixels stay 0."""
    if sigma_px <= 0:
        return depth.copy()
    valid = depth > 0
    if not valid.any():
        return depth.copy()
    sigma_range = float(jump_abs + jump_rel * np.median(depth[valid]))
    d = int(2 * np.ceil(2 * sigma_px) + 1)  # the window: 2 sigma each side
    out = cv2.bilateralFilter(depth.astype(np.float32), d, sigma_range, sigma_px).astype(np.float64)
    out[~valid] = 0.0
    result: FloatArray = out
    return result


@dataclass
class DepthLevel:
    """One smoothing level of a camera's depth stack: what residuals read (``values``), what
    Jacobians read (``grad_values``) and where a bilinear sample is allowed (``cell_valid``).

    For speed the four corners of every cell are stored side by side (``corners``, float32,
    NaN where the cell is not valid), so a bilinear lookup is one row gather per point."""

    values: FloatArray  # (F, H, W)
    grad_values: FloatArray  # (F, H, W)
    cell_valid: BoolArray  # (F, H-1, W-1)
    corners: NDArray[np.float32] = field(init=False, repr=False)  # (F*H*W, 4): d00, d01, d10, d11
    grad_corners: NDArray[np.float32] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.corners = _corner_table(self.values, self.cell_valid)
        self.grad_corners = (
            self.corners
            if self.grad_values is self.values
            else _corner_table(self.grad_values, self.cell_valid)
        )


def _corner_table(D: FloatArray, cells: BoolArray) -> NDArray[np.float32]:
    F, H, W = D.shape
    table = np.full((F, H, W, 4), np.nan, dtype=np.float32)
    table[:, :-1, :-1, 0] = D[:, :-1, :-1]
    table[:, :-1, :-1, 1] = D[:, :-1, 1:]
    table[:, :-1, :-1, 2] = D[:, 1:, :-1]
    table[:, :-1, :-1, 3] = D[:, 1:, 1:]
    table[:, :-1, :-1][~cells] = np.nan
    return table.reshape(F * H * W, 4)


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
    jump_rel: float = 0.02
    jump_abs: float = 0.01
    grad_sigma_px: float = 1.0
    _levels: dict[tuple[float, float], DepthLevel] = field(default_factory=dict, repr=False)
    _smooth_cache: dict[float, FloatArray] = field(default_factory=dict, repr=False)
    _cells: BoolArray | None = field(default=None, init=False, repr=False)
    _edge_distance: NDArray[np.float32] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.raw.ndim != 3:
            raise ValueError(f"depth stack: expected shape (F, H, W), got {self.raw.shape}")

    @property
    def cells(self) -> BoolArray:
        """(F, H-1, W-1) clean cells of the raw maps (computed on first use)."""
        if self._cells is None:
            self._cells = jump_mask(self.raw, self.jump_rel, self.jump_abs)
        return self._cells

    @property
    def edge_distance(self) -> NDArray[np.float32]:
        """(F, H, W) distance (px) from each pixel to the nearest invalid cell, hole or depth jump:
        a point projected closer to an edge than the pose is uncertain may belong to the other
        side (computed on first use)."""
        if self._edge_distance is None:
            F, H, W = self.raw.shape
            dist = np.zeros((F, H, W), dtype=np.float32)
            for f in range(F):
                clean = np.zeros((H, W), dtype=np.uint8)
                clean[:-1, :-1] = self.cells[f]
                dist[f] = cv2.distanceTransform(clean, cv2.DIST_L2, 3)
            self._edge_distance = dist
        return self._edge_distance

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.raw.shape[1]), int(self.raw.shape[2])

    def level(self, sigma_px: float = 0.0, grad_sigma_px: float | None = None) -> DepthLevel:
        """The stack smoothed at ``sigma_px`` for residuals (0: raw values), with gradients read
        from a copy smoothed at ``max(sigma_px, grad_sigma_px)`` (default ``self.grad_sigma_px``).
        Cached per pair of sigmas."""
        gsig = max(float(sigma_px), self.grad_sigma_px if grad_sigma_px is None else float(grad_sigma_px))
        key = (float(sigma_px), gsig)
        if key not in self._levels:
            values = self._smoothed(float(sigma_px))
            grad_values = values if gsig == float(sigma_px) else self._smoothed(gsig)
            self._levels[key] = DepthLevel(values=values, grad_values=grad_values, cell_valid=self.cells)
        return self._levels[key]

    def _smoothed(self, sigma: float) -> FloatArray:
        if sigma <= 0:
            return self.raw
        if sigma not in self._smooth_cache:
            self._smooth_cache[sigma] = np.stack([self._smooth(d, sigma) for d in self.raw])
        return self._smooth_cache[sigma]

    def _smooth(self, depth: FloatArray, sigma: float) -> FloatArray:
        return smooth_depth(depth, sigma, self.jump_rel, self.jump_abs)

    def distance_to_edge(self, frame: NDArray[np.int64], uv: FloatArray) -> NDArray[np.float32]:
        """Pixels from ``uv`` (N, 2) to the nearest edge or hole (0 outside the image)."""
        _, H, W = self.raw.shape
        c = np.round(np.nan_to_num(uv, nan=-1.0)).astype(np.int64)
        inside = (c[:, 0] >= 0) & (c[:, 0] < W) & (c[:, 1] >= 0) & (c[:, 1] < H)
        c = np.where(inside[:, None], c, 0)
        out: NDArray[np.float32] = np.where(inside, self.edge_distance[frame, c[:, 1], c[:, 0]], 0.0).astype(
            np.float32
        )
        return out

    def sample_raw(self, frame: NDArray[np.int64], uv: FloatArray) -> DepthSample:
        """The raw maps sampled bilinearly at ``uv`` (N, 2) of frames ``frame`` (N,), without a
        gradient: the values and validity of ``sample_level(self.level(0.0), frame, uv, False)``
        (the corners rounded to float32 as its table stores them, a cell valid where
        :func:`jump_mask` says so) from the four corners of each point's cell alone, so that a
        caller with a few thousand points pays for no full-image level."""
        _, H, W = self.raw.shape
        u = uv[:, 0]
        v = uv[:, 1]
        with np.errstate(invalid="ignore"):
            inside = (u >= 0) & (u < W - 1) & (v >= 0) & (v < H - 1)  # False for NaN too
        at = np.flatnonzero(inside)  # only the points inside the image are looked up
        u_in, v_in = u[at], v[at]
        c0 = u_in.astype(np.int64)
        r0 = v_in.astype(np.int64)
        a = u_in - c0
        b = v_in - r0
        flat = (frame[at] * H + r0) * W + c0
        raw = self.raw.reshape(-1)
        # each corner from the map shifted by its offset: no index sums
        d00, d01, d10, d11 = raw[flat], raw[1:][flat], raw[W:][flat], raw[W + 1 :][flat]
        lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))  # as jump_mask tests the cell
        hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
        good = (lo > 0) & ((hi - lo) <= self.jump_abs + self.jump_rel * lo)
        q = [x.astype(np.float32).astype(np.float64) for x in (d00, d01, d10, d11)]
        wa, wb = 1.0 - a, 1.0 - b
        val = wb * (wa * q[0] + a * q[1]) + b * (wa * q[2] + a * q[3])
        with np.errstate(invalid="ignore"):
            # a cell that fails the jump test is invalid whatever its corners interpolate to (the
            # level's table holds NaN there); NaN compares False
            ok = good & (val > 0)
        valid = np.zeros(len(u), dtype=bool)
        valid[at] = ok
        value = np.zeros(len(u))
        value[at[ok]] = val[ok]
        return DepthSample(value=value, grad=np.zeros((len(u), 2)), valid=valid)

    def sample(self, frame: NDArray[np.int64], uv: FloatArray, sigma_px: float = 0.0) -> DepthSample:
        """Sample frames ``frame`` (N,) at pixels ``uv`` (N, 2) bilinearly (values smoothed at
        ``sigma_px``)."""
        return sample_level(self.level(sigma_px), frame, uv)


def sample_level(
    lvl: DepthLevel, frame: NDArray[np.int64], uv: FloatArray, want_grad: bool = True
) -> DepthSample:
    """Bilinear sample of a :class:`DepthLevel`; invalid samples get value 0 and gradient 0.
    ``want_grad=False`` skips the gradient (returned as zeros)."""
    _, H, W = lvl.values.shape
    u = uv[:, 0]
    v = uv[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (u >= 0) & (u < W - 1) & (v >= 0) & (v < H - 1)  # False for NaN too
    c0 = np.where(inside, u, 0.0).astype(np.int64)
    r0 = np.where(inside, v, 0.0).astype(np.int64)
    a = np.where(inside, u - c0, 0.0)
    b = np.where(inside, v - r0, 0.0)
    flat = (frame * H + r0) * W + c0
    q = lvl.corners[flat].astype(np.float64)  # (N, 4), NaN where the cell is invalid
    wa, wb = 1.0 - a, 1.0 - b
    value = wb * (wa * q[:, 0] + a * q[:, 1]) + b * (wa * q[:, 2] + a * q[:, 3])
    with np.errstate(invalid="ignore"):
        valid = inside & (value > 0)  # NaN compares False
    value = np.where(valid, value, 0.0)
    if not want_grad:
        return DepthSample(value=value, grad=np.zeros((len(u), 2)), valid=valid)
    g = q if lvl.grad_corners is lvl.corners else lvl.grad_corners[flat].astype(np.float64)
    du = wb * (g[:, 1] - g[:, 0]) + b * (g[:, 3] - g[:, 2])
    dv = wa * (g[:, 2] - g[:, 0]) + a * (g[:, 3] - g[:, 1])
    grad = np.where(valid[:, None], np.stack([du, dv], axis=1), 0.0)
    return DepthSample(value=value, grad=grad, valid=valid)
