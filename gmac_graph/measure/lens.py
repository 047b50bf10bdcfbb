"""Lens models and the pinhole view every solve works in.

A camera's lens maps a point's *undistorted* normalized coordinates ``x = (X/Z, Y/Z)`` to the
*distorted* normalized coordinates ``x_d`` whose pixel is ``K [x_d, 1]`` (OpenCV's convention):

* ``"radtan"`` (OpenCV ``projectPoints``): ``[k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[,
  tau_x, tau_y]]]]]`` with ``r^2 = x^2 + y^2``,
  ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
  + s1 r^2 + s2 r^4`` (and the same for y with p1, p2 swapped and s3, s4); a tilted sensor
  (``tau`` not zero) is not supported;
* ``"fisheye"`` (OpenCV ``fisheye``, Kannala-Brandt): ``[k1, k2, k3, k4]``, ``theta = atan(r)``,
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``, ``x_d = theta_d / r x``.

:func:`distort` is closed form; :func:`undistort` inverts it iteratively (Newton) to 1e-10 in
normalized units, and :func:`check_lens` rejects coefficients that are not finite or whose mapping
folds over inside the image (a non-monotonic radial profile: two rays on one pixel).

The solve never sees a lens: every camera is resampled once, at load, into a pinhole view
(:class:`PinholeView`) with the same focal length, grown to hold the whole distorted image (capped
at a half-angle of ``MAX_HALF_ANGLE_DEG``): colour bilinearly, depth bilinearly only inside cells
whose four pixels are measured and span no depth jump, else from the nearest pixel, so no depth is
ever blended across an occlusion edge. A depth camera that is not registered to colour is
registered into that view with a z-buffer (:func:`register_depth`). Measured against projecting
through the lens inside the factors, this keeps the factors, the association and the priors
unchanged (and as fast); the accuracy it reaches is in docs/benchmarks.md (issue 20).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import check_intrinsics, check_pose_matrix

FloatArray = NDArray[np.float64]

LENS_MODELS = ("radtan", "fisheye")
RADTAN_LENGTHS = (4, 5, 8, 12, 14)
MAX_HALF_ANGLE_DEG = 65.0  # the pinhole view holds rays up to this angle off the axis ...
MAX_GROWTH = 2.0  # ... and is at most this many times the original image's width and height
_JUMP_REL, _JUMP_ABS = 0.02, 0.01  # a depth jump (as in gmac_graph.measure.depth.DepthStack)
_DX, _DY = np.array([1.0, 0.0]), np.array([0.0, 1.0])


class LensError(ValueError):
    """Lens coefficients that cannot be used; the message names the field."""


@dataclass(frozen=True)
class Lens:
    """A distortion model and its coefficients (see the module docstring)."""

    model: str
    coeffs: tuple[float, ...]

    @property
    def is_identity(self) -> bool:
        """A pinhole: the radtan model with all coefficients 0 (a fisheye never is)."""
        return self.model == "radtan" and not any(self.coeffs)

    def radtan8(self) -> FloatArray:
        """The radial-tangential coefficients padded to 12 (k1, k2, p1, p2, k3, k4, k5, k6, s1..s4)."""
        c = np.zeros(12)
        c[: min(len(self.coeffs), 12)] = self.coeffs[:12]
        return c


def lens_from_json(dist: Any, dist_model: Any, where: str) -> Lens | None:
    """The lens of a camera entry (``dist``, ``dist_model``), None without ``dist``; raises
    :class:`LensError` naming ``where`` for a wrong model, count or a non-finite coefficient."""
    model = "radtan" if dist_model is None else dist_model
    if model not in LENS_MODELS:
        raise LensError(f"{where}.dist_model: expected one of {list(LENS_MODELS)}, got {dist_model!r:.40}")
    if dist is None:
        return None
    if not isinstance(dist, list | tuple) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in dist
    ):
        raise LensError(f"{where}.dist: expected a list of numbers, got {dist!r:.60}")
    coeffs = tuple(float(v) for v in dist)
    if model == "radtan" and len(coeffs) not in RADTAN_LENGTHS:
        raise LensError(
            f"{where}.dist: expected 4, 5, 8, 12 or 14 numbers [k1, k2, p1, p2, k3, ...] for the "
            f"radtan model, got {len(coeffs)}"
        )
    if model == "fisheye" and len(coeffs) != 4:
        raise LensError(
            f"{where}.dist: expected 4 numbers [k1, k2, k3, k4] for the fisheye model, got {len(coeffs)}"
        )
    if not all(math.isfinite(v) for v in coeffs):
        raise LensError(f"{where}.dist: expected finite numbers, got {list(coeffs)}")
    if model == "radtan" and len(coeffs) == 14 and (coeffs[12] or coeffs[13]):
        raise LensError(f"{where}.dist: a tilted sensor (tau_x, tau_y not zero) is not supported")
    return Lens(model=model, coeffs=coeffs)


def camera_lens(
    entry: dict[str, Any], where: str, cam_id: str, K: FloatArray, width: int, height: int
) -> tuple[Lens | None, DepthSensor | None]:
    """A camera entry's lens (``dist``, ``dist_model``) and depth sensor (``depth``: ``{width,
    height, K, dist?, dist_model?, T_color_depth}``), checked (:func:`check_lens`); raises
    :class:`LensError` naming the field and the camera."""
    try:
        lens = lens_from_json(entry.get("dist"), entry.get("dist_model"), where)
        if lens is not None:
            check_lens(lens, K, width, height, where)
    except LensError as exc:
        raise LensError(f"{exc} (camera {cam_id})") from exc
    d = entry.get("depth")
    if d is None:
        return lens, None
    w = f"{where}.depth"
    if not isinstance(d, dict):
        raise LensError(
            f"{w}: expected an object {{width, height, K, dist?, dist_model?, T_color_depth}} "
            f"(camera {cam_id})"
        )
    size = []
    for name in ("width", "height"):
        val = d.get(name)
        if not isinstance(val, int) or isinstance(val, bool) or val < 2:
            raise LensError(f"{w}.{name}: expected a positive integer, got {val!r:.40} (camera {cam_id})")
        size.append(val)
    try:
        K_d = check_intrinsics(d.get("K"), f"{w}.K (camera {cam_id})")
        T = check_pose_matrix(d.get("T_color_depth"), f"{w}.T_color_depth (camera {cam_id})")
        lens_d = lens_from_json(d.get("dist"), d.get("dist_model"), w)
        if lens_d is not None:
            check_lens(lens_d, K_d, size[0], size[1], w)
    except LensError as exc:
        raise LensError(f"{exc} (camera {cam_id})") from exc
    except ValueError as exc:
        raise LensError(str(exc)) from exc
    return lens, DepthSensor(width=size[0], height=size[1], K=K_d, lens=lens_d, T_color_depth=T)


def lens_name(dist: Any, dist_model: Any) -> str:
    """How a report names a camera's lens: ``pinhole``, ``radtan (5)``, ``fisheye (4)``, ..."""
    if not dist:
        return "pinhole"
    return f"{dist_model or 'radtan'} ({len(dist)})"


# --------------------------------------------------------------------------------------------
# the models: pure functions of normalized coordinates (N, 2)


def distort(lens: Lens, xy: FloatArray) -> FloatArray:
    """Distorted normalized coordinates (N, 2) of undistorted ones ``xy`` (N, 2) (= X/Z, Y/Z)."""
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    if lens.model == "fisheye":
        k1, k2, k3, k4 = lens.coeffs
        r = np.sqrt(r2)
        th = np.arctan(r)
        th2 = th * th
        th_d = th * (1.0 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))))
        scale = np.where(r > 1e-12, th_d / np.maximum(r, 1e-12), 1.0)
        out: FloatArray = xy * scale[:, None]
        return out
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = lens.radtan8()
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + s1 * r2 + s2 * r2 * r2
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + s3 * r2 + s4 * r2 * r2
    return np.stack([xd, yd], axis=1)


def radial_profile(lens: Lens, r: FloatArray) -> FloatArray:
    """The distorted radius of an undistorted radius ``r`` (tangential and prism terms left out);
    for the fisheye model ``r`` is ``tan(theta)``."""
    xy = np.stack([r, np.zeros_like(r)], axis=1)
    if lens.model == "radtan":
        c = lens.radtan8()
        c[[2, 3, 8, 9, 10, 11]] = 0.0
        lens = Lens("radtan", tuple(float(v) for v in c))
    return distort(lens, xy)[:, 0]


def undistort(lens: Lens, xy_d: FloatArray, iterations: int = 30) -> FloatArray:
    """Undistorted normalized coordinates (N, 2) of distorted ones (Newton's method; a point whose
    iteration does not converge, or a fisheye angle of 90 deg or more, comes back NaN)."""
    xy_d = np.asarray(xy_d, dtype=np.float64)
    if lens.model == "fisheye":
        k1, k2, k3, k4 = lens.coeffs
        th_d = np.linalg.norm(xy_d, axis=1)
        th = th_d.copy()
        for _ in range(iterations):
            t2 = th * th
            f = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - th_d
            df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            th = th - f / np.where(np.abs(df) > 1e-12, df, 1e-12)
        t2 = th * th
        resid = np.abs(th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - th_d)
        ok = (resid < 1e-9) & (th >= 0) & (th < math.pi / 2 - 1e-6)
        scale = np.where(th_d > 1e-12, np.tan(np.where(ok, th, 0.0)) / np.maximum(th_d, 1e-12), 1.0)
        out = xy_d * scale[:, None]
        out[~ok] = np.nan
        return out
    xy = xy_d.copy()
    h = 1e-7
    for _ in range(iterations):
        f = distort(lens, xy) - xy_d
        if not np.nanmax(np.abs(f), initial=0.0) > 1e-14:
            break
        ex = (distort(lens, xy + _DX * h) - distort(lens, xy - _DX * h)) / (2 * h)
        ey = (distort(lens, xy + _DY * h) - distort(lens, xy - _DY * h)) / (2 * h)
        a, c = ex[:, 0], ex[:, 1]  # d(xd, yd)/dx
        b, d = ey[:, 0], ey[:, 1]  # d(xd, yd)/dy
        det = a * d - b * c
        det = np.where(np.abs(det) > 1e-12, det, 1e-12)
        dx = (d * f[:, 0] - b * f[:, 1]) / det
        dy = (-c * f[:, 0] + a * f[:, 1]) / det
        step = np.stack([dx, dy], axis=1)
        norm = np.linalg.norm(step, axis=1, keepdims=True)
        xy = xy - step * np.minimum(1.0, 0.5 / np.maximum(norm, 1e-300))  # damped far from the root
    bad = np.linalg.norm(distort(lens, xy) - xy_d, axis=1) > 1e-10
    xy[bad] = np.nan
    return xy


def fold_radius(lens: Lens) -> tuple[float, float]:
    """Where the radial profile stops rising: the undistorted radius (``tan(theta)`` for the
    fisheye) and the distorted radius reached there (inf, and the profile's end, when it rises
    out to 20 (radtan) or 89 deg (fisheye))."""
    if lens.model == "radtan":
        r = np.linspace(0.0, 20.0, 40001)
        prof = radial_profile(lens, r)
    else:  # in the angle off the axis, out to 179 deg (a fisheye may see behind its plane)
        k1, k2, k3, k4 = lens.coeffs
        th = np.linspace(0.0, math.radians(179.0), 40001)
        t2 = th * th
        prof = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        r = np.where(th < math.pi / 2, np.tan(np.minimum(th, 1.5707)), math.inf)
    if not np.all(np.isfinite(prof)):
        first_bad = int(np.argmin(np.isfinite(prof)))
        prof, r = prof[:first_bad], r[:first_bad]
        if len(prof) < 2:
            return 0.0, 0.0
    rising = np.diff(prof) > 0
    if rising.all():
        return math.inf, float(prof[-1])
    k = int(np.argmin(rising))
    return float(r[k]), float(prof[: k + 1].max())


def check_lens(lens: Lens, K: FloatArray, width: int, height: int, where: str) -> None:
    """Raise :class:`LensError` (naming ``where``) unless the lens maps the image one to one:
    its radial profile rises monotonically out to the image's farthest corner, its Jacobian keeps
    a positive determinant there, and every pixel of the image border and of a grid over it
    undistorts and distorts back to within 1e-3 px."""
    corners = np.array([[0.0, 0.0], [width - 1.0, 0.0], [0.0, height - 1.0], [width - 1.0, height - 1.0]])
    norm_c = (corners - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    r_need = float(np.linalg.norm(norm_c, axis=1).max())
    _, reach = fold_radius(lens)
    if not reach > r_need * 1.001:
        raise LensError(
            f"{where}.dist: the {lens.model} mapping is not monotonic over the image: its radial profile "
            f"turns back at a distorted radius of {reach:.3f} (normalized), short of the image corner "
            f"at {r_need:.3f}"
        )
    cols = np.linspace(0.0, width - 1.0, 33)
    rows = np.linspace(0.0, height - 1.0, 25)
    grid = np.stack(np.meshgrid(cols, rows), axis=-1).reshape(-1, 2)
    xy_d = (grid - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    xy = undistort(lens, xy_d)
    back = distort(lens, np.nan_to_num(xy)) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    err = np.linalg.norm(back - grid, axis=1)
    if lens.model == "fisheye":  # rays 90 deg or more off the axis have no (X/Z, Y/Z); the
        keep = np.all(np.isfinite(xy), axis=1)  # monotonic profile (no other terms) covers them
        xy, err, grid = xy[keep], err[keep], grid[keep]
    h = 1e-6
    xy0 = np.nan_to_num(xy)
    ex = (distort(lens, xy0 + _DX * h) - distort(lens, xy0 - _DX * h)) / (2 * h)
    ey = (distort(lens, xy0 + _DY * h) - distort(lens, xy0 - _DY * h)) / (2 * h)
    det = ex[:, 0] * ey[:, 1] - ey[:, 0] * ex[:, 1]
    if np.any(~np.isfinite(xy)) or float(err.max()) > 1e-3 or float(det.min()) <= 0:
        bad = int(np.argmax(np.where(np.isfinite(err), err, np.inf) + (det <= 0) * 1e9))
        raise LensError(
            f"{where}.dist: the {lens.model} mapping is not one to one over the image (at pixel "
            f"({grid[bad, 0]:.0f}, {grid[bad, 1]:.0f}) it cannot be inverted)"
        )


def pixel_rays(lens: Lens | None, K: FloatArray, width: int, height: int) -> FloatArray:
    """Every pixel's ray ``(X/Z, Y/Z, 1)`` through the lens: (3, H, W); NaN where none exists."""
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    xy_d = np.stack([(cols.ravel() - K[0, 2]) / K[0, 0], (rows.ravel() - K[1, 2]) / K[1, 1]], axis=1)
    xy_d[:, 0] -= K[0, 1] * xy_d[:, 1] / K[0, 0]  # skew
    xy = xy_d if lens is None or lens.is_identity else undistort(lens, xy_d)
    out = np.stack([xy[:, 0], xy[:, 1], np.ones(len(xy))]).reshape(3, height, width)
    return out


# --------------------------------------------------------------------------------------------
# the pinhole view


@dataclass(frozen=True, eq=False)
class DepthSensor:
    """A depth camera that is not registered to colour: its own size, intrinsics, lens and
    ``T_color_depth`` (4x4, maps points of the depth camera into the colour camera). Equal (and
    hashed) by value, so the views built from it are cached across loads."""

    width: int
    height: int
    K: FloatArray
    lens: Lens | None
    T_color_depth: FloatArray

    def _identity(self) -> tuple[Any, ...]:
        return (self.width, self.height, _key(self.K), self.lens, _key(self.T_color_depth))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, DepthSensor) and self._identity() == other._identity()

    def __hash__(self) -> int:
        return hash(self._identity())


@dataclass(frozen=True, eq=False)
class PinholeView:
    """A camera resampled into a pinhole image: ``K`` (3, 3) and ``(width, height)`` of the view,
    the source pixel of every view pixel (``map_x``, ``map_y``, float32, (H, W)), and the depth
    sensor when depth is not registered to colour. Without a lens and a depth sensor it is the
    identity (``map_x`` is None)."""

    K: FloatArray
    width: int
    height: int
    map_x: NDArray[np.float32] | None
    map_y: NDArray[np.float32] | None
    depth_sensor: DepthSensor | None = None
    lens: Lens | None = None
    source_size: tuple[int, int] = (0, 0)  # (height, width) of the images the maps read

    def image(self, img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """A colour (or grey) image of the camera resampled bilinearly into the view."""
        if self.map_x is None or self.map_y is None:
            return img
        out = cv2.remap(img, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(out, dtype=np.uint8)

    def depth(self, depth_m: FloatArray) -> FloatArray:
        """A depth map (metres, 0 unmeasured) of the camera (of its depth sensor when it has one)
        in the view: registered with a z-buffer, or resampled without blending across edges."""
        if self.depth_sensor is not None:
            return register_depth(depth_m, self.depth_sensor, self.K, self.width, self.height)
        if self.map_x is None or self.map_y is None:
            return depth_m
        if depth_m.shape != self._lut.shape:
            return resample_depth(depth_m, self.map_x, self.map_y)
        return self._lut.resample(depth_m)

    @cached_property
    def _lut(self) -> _DepthLookup:
        assert self.map_x is not None and self.map_y is not None
        return _DepthLookup.of(self.map_x, self.map_y, self.source_size)


@dataclass(frozen=True)
class _DepthLookup:
    """:func:`resample_depth`'s gathers for fixed maps, computed once per view: the flat indices of
    every view pixel's nearest source pixel and of its cell's four corners, and the bilinear
    weights (the maps do not change, so each depth map is four gathers and a blend)."""

    shape: tuple[int, int]  # the source's (H, W)
    out_shape: tuple[int, int]  # the view's
    inside: NDArray[np.bool_]
    nearest: NDArray[np.int64]
    corner: NDArray[np.int64]  # (4, N): d00, d01, d10, d11
    a: FloatArray
    b: FloatArray
    in_cell: NDArray[np.bool_]

    @staticmethod
    def of(map_x: NDArray[np.float32], map_y: NDArray[np.float32], shape: tuple[int, int]) -> _DepthLookup:
        H, W = shape
        u = map_x.astype(np.float64).ravel()
        v = map_y.astype(np.float64).ravel()
        inside = (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
        nearest = np.clip(np.rint(v), 0, H - 1).astype(np.int64) * W + np.clip(np.rint(u), 0, W - 1).astype(
            np.int64
        )
        c0 = np.clip(np.floor(u), 0, W - 2).astype(np.int64)
        r0 = np.clip(np.floor(v), 0, H - 2).astype(np.int64)
        f = r0 * W + c0
        corner = np.stack([f, f + 1, f + W, f + W + 1])
        in_cell = inside & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        a = np.clip(u - c0, 0.0, 1.0)
        b = np.clip(v - r0, 0.0, 1.0)
        return _DepthLookup(shape, (map_x.shape[0], map_x.shape[1]), inside, nearest, corner, a, b, in_cell)

    def resample(self, depth_m: FloatArray) -> FloatArray:
        flat = depth_m.ravel()
        d00, d01, d10, d11 = flat[self.corner]
        lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
        hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
        clean = self.in_cell & (lo > 0) & (hi - lo <= _JUMP_ABS + _JUMP_REL * lo)
        a, b = self.a, self.b
        bil = (1 - b) * ((1 - a) * d00 + a * d01) + b * ((1 - a) * d10 + a * d11)
        out = np.where(clean, bil, np.where(self.inside, flat[self.nearest], 0.0))
        result: FloatArray = out.reshape(self.out_shape)
        return result


def resample_depth(depth_m: FloatArray, map_x: NDArray[np.float32], map_y: NDArray[np.float32]) -> FloatArray:
    """``depth_m`` (H, W) read at the source positions ``(map_x, map_y)`` (h, w): bilinear inside a
    cell whose four pixels are measured and span no depth jump (``2 cm + 2 %``), the nearest
    pixel elsewhere (so an occlusion edge is never blended), 0 outside the image."""
    H, W = depth_m.shape
    u = map_x.astype(np.float64)
    v = map_y.astype(np.float64)
    inside = (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
    cn = np.clip(np.rint(u), 0, W - 1).astype(np.int64)
    rn = np.clip(np.rint(v), 0, H - 1).astype(np.int64)
    out = np.where(inside, depth_m[rn, cn], 0.0)
    c0 = np.clip(np.floor(u), 0, W - 2).astype(np.int64)
    r0 = np.clip(np.floor(v), 0, H - 2).astype(np.int64)
    d00, d01 = depth_m[r0, c0], depth_m[r0, c0 + 1]
    d10, d11 = depth_m[r0 + 1, c0], depth_m[r0 + 1, c0 + 1]
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    a = np.clip(u - c0, 0.0, 1.0)
    b = np.clip(v - r0, 0.0, 1.0)
    clean = inside & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    clean &= (lo > 0) & (hi - lo <= _JUMP_ABS + _JUMP_REL * lo)
    bil = (1 - b) * ((1 - a) * d00 + a * d01) + b * ((1 - a) * d10 + a * d11)
    result: FloatArray = np.where(clean, bil, out)
    return result


def register_depth(
    depth_m: FloatArray, sensor: DepthSensor, K_view: FloatArray, width: int, height: int
) -> FloatArray:
    """Depth of the sensor (metres, (h, w) of the sensor) in a pinhole view ``K_view`` of
    ``(width, height)``: every measured pixel lifted through the sensor's lens, moved by
    ``T_color_depth`` and splatted to the four view pixels around it, the nearest surface kept (a z-buffer);
    view pixels no measurement reaches stay 0."""
    if depth_m.shape != (sensor.height, sensor.width):
        raise ValueError(
            f"depth: expected the depth sensor's {sensor.width}x{sensor.height}, "
            f"got {depth_m.shape[1]}x{depth_m.shape[0]}"
        )
    rays = _rays_cached(sensor.lens, _key(sensor.K), sensor.width, sensor.height).reshape(3, -1)
    z = depth_m.ravel()
    ok = (z > 0) & np.isfinite(rays[0])
    X = rays[:, ok] * z[ok]
    R, t = sensor.T_color_depth[:3, :3], sensor.T_color_depth[:3, 3]
    p = R @ X + t[:, None]
    front = p[2] > 1e-3
    p = p[:, front]
    uv = K_view @ (p / p[2])
    # each point covers the four view pixels around where it lands (a one-pixel splat would leave
    # gaps, through which the far side would show, wherever the view magnifies the sensor)
    c0 = np.floor(uv[0]).astype(np.int64)
    r0 = np.floor(uv[1]).astype(np.int64)
    out = np.full(width * height, np.inf)
    for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
        c, r = c0 + dc, r0 + dr
        inside = (c >= 0) & (c < width) & (r >= 0) & (r < height)
        np.minimum.at(out, r[inside] * width + c[inside], p[2, inside])
    out[~np.isfinite(out)] = 0.0
    result: FloatArray = out.reshape(height, width)
    return result


def _key(K: FloatArray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(K, dtype=np.float64).ravel())


@lru_cache(maxsize=64)
def _rays_cached(lens: Lens | None, K_key: tuple[float, ...], width: int, height: int) -> FloatArray:
    out = pixel_rays(lens, np.array(K_key).reshape(3, 3), width, height)
    out.setflags(write=False)
    return out


def make_view(
    K: FloatArray, width: int, height: int, lens: Lens | None, depth_sensor: DepthSensor | None = None
) -> PinholeView:
    """The pinhole view of a camera (cached per camera model): the identity without a lens; else
    the same focal length, the principal point and size grown to hold the undistorted image
    (up to ``MAX_HALF_ANGLE_DEG`` off the axis and ``MAX_GROWTH`` times the size)."""
    lens = None if lens is None or lens.is_identity else lens
    return _view_cached(_key(K), width, height, lens, depth_sensor)


@lru_cache(maxsize=64)
def _view_cached(
    K_key: tuple[float, ...], width: int, height: int, lens: Lens | None, depth_sensor: DepthSensor | None
) -> PinholeView:
    K = np.array(K_key).reshape(3, 3)
    if lens is None:
        return PinholeView(K=K, width=width, height=height, map_x=None, map_y=None, depth_sensor=depth_sensor)
    fx, fy = float(K[0, 0]), float(K[1, 1])
    # the undistorted image's border (dense), bounded by the half-angle cap and the growth cap
    n = 256
    t = np.linspace(0.0, 1.0, n)
    border = np.concatenate(
        [
            np.stack([t * (width - 1), np.zeros(n)], 1),
            np.stack([t * (width - 1), np.full(n, height - 1.0)], 1),
            np.stack([np.zeros(n), t * (height - 1)], 1),
            np.stack([np.full(n, width - 1.0), t * (height - 1)], 1),
        ]
    )
    xy = undistort(lens, (border - K[:2, 2]) / np.array([fx, fy]))
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    cap = math.tan(math.radians(MAX_HALF_ANGLE_DEG))
    x0, x1 = max(float(xy[:, 0].min()), -cap), min(float(xy[:, 0].max()), cap)
    y0, y1 = max(float(xy[:, 1].min()), -cap), min(float(xy[:, 1].max()), cap)
    # grow about the principal point at most MAX_GROWTH times each way
    x0 = max(x0, -MAX_GROWTH * K[0, 2] / fx)
    x1 = min(x1, MAX_GROWTH * (width - 1 - K[0, 2]) / fx)
    y0 = max(y0, -MAX_GROWTH * K[1, 2] / fy)
    y1 = min(y1, MAX_GROWTH * (height - 1 - K[1, 2]) / fy)
    cx, cy = math.ceil(-x0 * fx), math.ceil(-y0 * fy)
    w_out = cx + math.ceil(x1 * fx) + 1
    h_out = cy + math.ceil(y1 * fy) + 1
    K_out = np.array([[fx, 0.0, float(cx)], [0.0, fy, float(cy)], [0.0, 0.0, 1.0]])
    cols, rows = np.meshgrid(np.arange(w_out, dtype=np.float64), np.arange(h_out, dtype=np.float64))
    q = np.stack([(cols.ravel() - cx) / fx, (rows.ravel() - cy) / fy], axis=1)
    d = distort(lens, q)
    # beyond the radius where the radial profile folds back, a ray would land on a pixel that
    # belongs to another ray: such view pixels stay outside the image
    r_fold, _ = fold_radius(lens)
    d[np.linalg.norm(q, axis=1) >= r_fold] = -1e6
    src_u = fx * d[:, 0] + K[0, 1] * d[:, 1] + K[0, 2]
    src_v = fy * d[:, 1] + K[1, 2]
    map_x = src_u.reshape(h_out, w_out).astype(np.float32)
    map_y = src_v.reshape(h_out, w_out).astype(np.float32)
    return PinholeView(
        K=K_out,
        width=w_out,
        height=h_out,
        map_x=map_x,
        map_y=map_y,
        depth_sensor=depth_sensor,
        lens=lens,
        source_size=(height, width),
    )
