"""What the prior's pair sources share about one camera: its depth as points and normals, a
band-passed image, and a sample of clean surface points for verification.

Built once per camera (a few tens of milliseconds at 640x480), then read by every source and by
the verification of every pair the camera is in.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import rays

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass
class View:
    """One camera's first frame, prepared for registration.

    ``P`` (H, W, 3) back-projected points (camera axes, metres; zero where depth is invalid),
    ``N`` (H/2, W/2, 3) unit normals facing the camera on every second pixel (zero where no clean
    surface), ``clean`` (H/2, W/2) where both are valid; ``band`` (H, W) the band-passed grey
    image (None without an image); ``X``/``n``/``uv`` a random sample of clean points with their
    normals and (full-resolution) pixels.
    """

    K: FloatArray
    depth: FloatArray
    P: FloatArray
    N: FloatArray
    clean: BoolArray
    gray: NDArray[np.uint8] | None
    band: FloatArray | None
    X: FloatArray
    n: FloatArray
    uv: NDArray[np.int64]

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape[0], self.depth.shape[1]

    @property
    def has_depth(self) -> bool:
        return len(self.X) > 0


def band_pass(image: NDArray[np.uint8], inner: float = 1.0, outer: float = 4.0) -> FloatArray:
    """Texture at a few pixels' scale (a difference of Gaussians): shading and exposure drop out."""
    gray = (image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)).astype(np.float32)
    out: FloatArray = (cv2.GaussianBlur(gray, (0, 0), inner) - cv2.GaussianBlur(gray, (0, 0), outer)).astype(
        np.float64
    )
    return out


def normals_from_points(P: FloatArray, valid: BoolArray, step: int = 2, max_jump: float = 0.04) -> FloatArray:
    """Unit normals (H, W, 3) from central differences ``step`` pixels wide, turned to face the
    camera; zero where a neighbour is invalid or the depth jumps by more than ``max_jump`` times
    the depth (an occluding edge, where a difference spans two surfaces)."""
    _, _, _ = P.shape
    N = np.zeros_like(P)
    s = step
    c = P[s:-s, s:-s]
    du = P[s:-s, 2 * s :] - P[s:-s, : -2 * s]
    dv = P[2 * s :, s:-s] - P[: -2 * s, s:-s]
    ok = valid[s:-s, s:-s] & valid[s:-s, 2 * s :] & valid[s:-s, : -2 * s]
    ok &= valid[2 * s :, s:-s] & valid[: -2 * s, s:-s]
    z = c[..., 2]
    lim = max_jump * np.maximum(z, 1e-3) * 2 * s
    ok &= (np.abs(du[..., 2]) < lim) & (np.abs(dv[..., 2]) < lim)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    ok &= norm > 1e-12
    n = n / np.maximum(norm, 1e-12)[..., None]
    # face the camera: n . X < 0
    flip = np.einsum("hwk,hwk->hw", n, c) > 0
    n[flip] *= -1.0
    # grazing views measure badly: keep normals within ~80 deg of the viewing ray
    cos = -np.einsum("hwk,hwk->hw", n, c) / np.maximum(np.linalg.norm(c, axis=-1), 1e-9)
    ok &= cos > 0.17
    N[s:-s, s:-s] = np.where(ok[..., None], n, 0.0)
    return N


_RAYS: dict[tuple[float, ...], FloatArray] = {}


def _rays(K: FloatArray, H: int, W: int) -> FloatArray:
    """``K^-1 [u, v, 1]`` for every pixel (H, W, 3), cached per intrinsics and size."""
    key = (*np.asarray(K, dtype=np.float64).ravel().tolist(), float(H), float(W))
    if key not in _RAYS:
        if len(_RAYS) > 16:
            _RAYS.clear()
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        _RAYS[key] = rays(K, np.stack([uu, vv], axis=-1))
    return _RAYS[key]


def make_view(
    depth: FloatArray | None,
    image: NDArray[np.uint8] | None,
    K: FloatArray,
    n_points: int,
    rng: np.random.Generator,
) -> View:
    """A :class:`View` of one frame (``depth`` in metres, 0 = invalid; either may be missing).
    Normals and the clean mask are computed on every second pixel (``N``, ``clean`` are
    (H/2, W/2)): the sources and the checks sample surfaces, not pixels."""
    if depth is None:
        H, W = (image.shape[0], image.shape[1]) if image is not None else (1, 1)
        depth = np.zeros((H, W))
    H, W = depth.shape
    # a 3x3 median drops isolated speckle before differences are taken
    med = cv2.medianBlur(depth.astype(np.float32), 3).astype(np.float64)
    valid = (depth > 0) & (med > 0) & (np.abs(med - depth) < 0.03 * np.maximum(depth, 0.1))
    dep = np.where(valid, med, 0.0)
    P = _rays(K, H, W) * dep[..., None]
    N = normals_from_points(P[::2, ::2], valid[::2, ::2], step=1, max_jump=0.08)
    clean = valid[::2, ::2] & np.any(N != 0.0, axis=-1)
    w = clean.shape[1]
    idx = np.flatnonzero(clean.ravel())
    if len(idx) > n_points:
        idx = np.sort(rng.choice(idx, size=n_points, replace=False))
    uv = np.stack([2 * (idx % w), 2 * (idx // w)], axis=1).astype(np.int64)
    gray = None
    band = None
    if image is not None:
        g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        gray = np.asarray(g, dtype=np.uint8)
        band = band_pass(gray, 2.0, 6.0)
    return View(
        K=np.asarray(K, dtype=np.float64),
        depth=dep,
        P=P,
        N=N,
        clean=clean,
        gray=gray,
        band=band,
        X=P[uv[:, 1], uv[:, 0]],
        n=N.reshape(-1, 3)[idx],
        uv=uv,
    )
