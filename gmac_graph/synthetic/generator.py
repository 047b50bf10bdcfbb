"""Synthetic RGB-D rigs with known extrinsics, for tests and benchmarks.

A textured room (floor, ceiling, four walls) holding boxes, spheres and vertical cylinders is
ray-cast analytically (vectorized numpy, no rendering library) from the cameras of a rig. The rig
stays fixed while the objects are re-placed at random in every frame, so each synchronized capture
adds information. Three rig kinds:

* ``"inward"``: cameras on an arc of 120-180 deg, 2-2.5 m around a cluster of objects, all looking
  at its centre (high pairwise overlap);
* ``"bar"``: cameras 0.2-0.3 m apart on a straight horizontal bar, facing forward at objects 1-4 m
  away in front of a back wall;
* ``"outward"``: cameras on a ring of 0.1-0.2 m radius in the middle of a furnished room, facing
  outward with a 40-45 deg yaw step, so adjacent cameras share only 20-40 % of their fields.

World frame: z up, floor at z = 0. Textures are blocky value noise (a hash of the cell index at
4, 12 and 40 cm) of the hit point in the object's own frame (the in-plane coordinates on flat faces
and unrolled cylinders, 3-D on spheres), times a per-object colour and a Lambertian shading by the
surface normal: a function of the surface point and the object only, so every camera sees the same
texture on the same surface. Octaves too fine for a pixel's footprint on the surface fade to their
mean, as a real pixel's area integration would, rather than aliasing into view-dependent patterns.
Depth is the z of the hit point in the camera frame (0 where nothing is hit or beyond
``max_range_m``), optionally with structured-light noise (:func:`depth_noise_sigma`) and with
grazing-incidence pixels (|cos| < 0.1) dropped, as real sensors do.

Rendering: every pixel's ray is intersected with every primitive whose projected bounding box
covers it (slab test for yaw-rotated boxes, quadratics for spheres and cylinders, planes for the
room), the nearest hit kept; the cameras of a frame render in parallel threads.

Everything random comes from ``np.random.default_rng(seed)``, split into independent streams for
the rig and objects, the priors and the depth noise: the same seed with ``depth_noise`` on or off
gives the same geometry and images.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import FloatArray, invert, perturb
from gmac_graph.io.scene import Camera, Frame, Scene
from gmac_graph.measure.lens import DepthSensor, Lens, check_lens, lens_from_json, pixel_rays
from gmac_graph.synthetic.artefacts import (
    check_artefacts,
    correlated_noise,
    fixed_pattern,
    low_texture,
    missing_regions,
    occlusion_edges,
    speckle,
)

RigKind = Literal["inward", "bar", "outward"]
IntArray = NDArray[np.int64]

_KINDS: tuple[str, ...] = ("inward", "bar", "outward")
_NOISE_SIGMA0_M = 0.0012
_NOISE_SIGMA2_M = 0.0019  # per m^2 of (z - 0.4 m)
_NOISE_Z0_M = 0.4
_GRAZING_COS = 0.1
# texture band limit (see _value_noise): octaves fade out between these cell sizes in pixels
_AA_FULL = 3.0
_AA_NONE = 1.5
_AA_MIN_COS = 0.05
_LIGHT = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
# (cell size m, weight, grid offset in cells) of the value-noise octaves
_OCTAVES: tuple[tuple[float, float, float], ...] = (
    (0.04, 0.30, 0.31),
    (0.12, 0.35, 0.57),
    (0.40, 0.35, 0.13),
)


@dataclass(frozen=True)
class SyntheticOptions:
    """What :func:`make_rig` generates. ``fy = fx``, ``cx = (width - 1) / 2``, ``cy = (height - 1) / 2``."""

    kind: RigKind = "inward"
    n_cameras: int = 6
    n_frames: int = 2
    width: int = 640
    height: int = 480
    fx: float = 525.0
    depth_noise: bool = True  # sigma(z) = 1.2 mm + 1.9 mm * (z - 0.4 m)^2, Gaussian, per pixel
    prior_rot_deg: float = 1.1  # each non-reference prior: the truth rotated by exactly this ...
    prior_trans_m: float = 0.05  # ... and translated by exactly this (random axis and direction)
    max_range_m: float = 6.0  # depth beyond this (and rays that hit nothing) -> 0
    depth_scale: float = 1000.0
    seed: int = 0
    # sensor artefacts (names from gmac_graph.synthetic.artefacts.ARTEFACTS, or "all"); () renders clean depth
    artefacts: tuple[str, ...] = ()
    speckle_fraction: float = 0.02  # "speckle": share of pixels dropped
    fixed_pattern: float = 0.003  # "correlated": relative scale error of the per-camera pattern
    correlated_noise: bool = True  # "correlated": per-frame noise correlated over 3 px (False: the
    # fixed pattern alone, on independent per-pixel noise)
    fov_deg: float | None = None  # horizontal field of view; overrides fx when given
    spacing_deg: float | None = None  # inward rigs: angle between neighbouring cameras
    # real cameras (issue 20): every camera's lens (rendered through it: each pixel's ray is the
    # undistorted pixel), each camera's depth gain and offset (measured = gain * z + offset), and a
    # depth sensor beside the colour camera (not registered to it)
    dist: tuple[float, ...] = ()  # () a pinhole; else the coefficients of dist_model
    dist_model: str = "radtan"  # "radtan" | "fisheye"
    depth_gains: tuple[float, ...] = ()  # one per camera, or () for all 1
    depth_offsets_m: tuple[float, ...] = ()  # one per camera, or () for all 0
    depth_sensor_m: tuple[float, float, float] | None = None  # the depth sensor's offset in the
    # colour camera's axes (T_color_depth's translation); None: depth registered to colour
    depth_sensor_focal: float = 0.9  # its focal length, as a share of the colour camera's

    @property
    def focal(self) -> float:
        if self.fov_deg is None:
            return self.fx
        if self.dist_model == "fisheye" and self.dist:  # equidistant: radius = f theta
            return (self.width / 2.0) / math.radians(self.fov_deg / 2.0)
        return (self.width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def lens(self) -> Lens | None:
        return lens_from_json(list(self.dist), self.dist_model, "dist") if self.dist else None


def depth_noise_sigma(z: FloatArray) -> FloatArray:
    """Standard deviation (m) of the structured-light depth noise at depth ``z`` (m):
    ``1.2 mm + 1.9 mm * (z - 0.4 m)^2``."""
    zz = np.asarray(z, dtype=np.float64)
    out: FloatArray = _NOISE_SIGMA0_M + _NOISE_SIGMA2_M * (zz - _NOISE_Z0_M) ** 2
    return out


# --------------------------------------------------------------------------------------------
# texture (arrays of points are stored as (3, M): one row per coordinate, for fast numpy)

_U32 = np.uint32
_ROW_MUL = (_U32(0x9E3779B1), _U32(0x85EBCA77), _U32(0xC2B2AE3D))
KeyArray = NDArray[np.uint32]


def _fmix32(h: KeyArray) -> KeyArray:
    """MurmurHash3's 32-bit finalizer, in place."""
    h ^= h >> _U32(16)
    h *= _U32(0x85EBCA6B)
    h ^= h >> _U32(13)
    h *= _U32(0xC2B2AE35)
    h ^= h >> _U32(16)
    return h


def _value_noise(tc: FloatArray, keys: KeyArray, footprint: FloatArray | None = None) -> FloatArray:
    """Blocky multi-scale value noise in [0, 1] of texture coordinates ``tc`` (2 or 3, M) in
    metres on surfaces identified by ``keys`` (M,): a hash of the cell index at every octave.

    ``footprint`` (M,), the size in metres of the pixel on the surface, band-limits the result
    as a camera's pixel area does: an octave whose cells span fewer than ``_AA_FULL`` pixels fades
    to its mean (gone below ``_AA_NONE``) instead of aliasing into view-dependent patterns."""
    out = np.zeros(tc.shape[1])
    for n, (size, weight, offset) in enumerate(_OCTAVES):
        h = keys * _U32(0x27D4EB2F) + _U32(0x165667B1 * (n + 1) & 0xFFFFFFFF)
        for r in range(tc.shape[0]):
            cell = np.floor(tc[r] * (1.0 / size) + offset).astype(np.int32).view(np.uint32)
            cell *= _ROW_MUL[r]
            h ^= cell
            h = _fmix32(h)
        value = (h >> _U32(8)).astype(np.float64) * (1.0 / 2.0**24)
        if footprint is not None:
            fade = np.clip((size / footprint - _AA_NONE) * (1.0 / (_AA_FULL - _AA_NONE)), 0.0, 1.0)
            value -= 0.5
            value *= fade
            value += 0.5
        out += weight * value
    # stretch the contrast (a sum of octaves clusters around 0.5)
    out -= 0.5
    out *= 1.8
    out += 0.5
    stretched: FloatArray = np.clip(out, 0.0, 1.0)
    return stretched


# --------------------------------------------------------------------------------------------
# primitives (world frame); ray directions d (3, M) need not be unit vectors, t is in units of |d|


@dataclass
class _Surface:
    """What shading needs at M hit points."""

    lambert: FloatArray | float  # n . light (M,) or one value for a plane
    abs_nd: FloatArray  # |n . d| (M,): |cos incidence| times |d|
    tc: FloatArray  # (2 or 3, M) texture coordinates in metres
    keys: KeyArray  # (M,) surface keys (object and face)


class _Primitive:
    """A textured solid of one colour. ``intersect`` gives the ray parameter of the first hit
    (inf: none) of rays ``o + t d``; ``surface`` describes the hit points ``X`` (3, M)."""

    key: int
    color: FloatArray  # (3,) BGR in [0, 1]

    def corners(self) -> FloatArray | None:
        """World corners (N, 3) of a bounding box, or None when the primitive may fill the image."""
        return None

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        raise NotImplementedError

    def surface(self, X: FloatArray, d: FloatArray) -> _Surface:
        raise NotImplementedError

    def _keys(self, m: int, face: IntArray | int = 0) -> KeyArray:
        return (np.zeros(m, dtype=np.uint32) + _U32(self.key * 8)) + np.asarray(face, dtype=np.uint32)


_PLANE_AXES = ((1, 2), (0, 2), (0, 1))  # in-plane axes of a plane of constant x, y, z


class _RoomFace(_Primitive):
    """One face of the room (floor, ceiling or a wall): the plane ``X[axis] = value`` seen from
    inside, its normal (``sign`` along ``axis``) pointing into the room. Rays start inside the
    room, so the nearest face a ray meets is where it leaves the room: no bounds test is needed."""

    def __init__(
        self, lo: FloatArray, hi: FloatArray, axis: int, upper: bool, key: int, color: FloatArray
    ) -> None:
        self.axis = axis
        self.value = float(hi[axis] if upper else lo[axis])
        self.sign = -1.0 if upper else 1.0
        self.key = key
        self.color = color
        a, b = _PLANE_AXES[axis]
        pts = []
        for pa in (lo[a], hi[a]):
            for pb in (lo[b], hi[b]):
                p = np.zeros(3)
                p[axis], p[a], p[b] = self.value, pa, pb
                pts.append(p)
        self._corners = np.array(pts)
        normal = np.zeros(3)
        normal[axis] = self.sign
        self._lambert = float(normal @ _LIGHT)

    def corners(self) -> FloatArray:
        return self._corners

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        da = d[self.axis]
        gap = self.value - o[self.axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = gap / da
        out: FloatArray = np.where(gap * da > 0, t, np.inf)
        return out

    def surface(self, X: FloatArray, d: FloatArray) -> _Surface:
        a, b = _PLANE_AXES[self.axis]
        return _Surface(self._lambert, np.abs(d[self.axis]), X[[a, b]], self._keys(X.shape[1]))


def _room_faces(lo: FloatArray, hi: FloatArray, colors: FloatArray) -> list[_Primitive]:
    return [
        _RoomFace(lo, hi, axis, upper, key=1 + 3 * upper + axis, color=colors[3 * upper + axis])
        for upper in (False, True)
        for axis in range(3)
    ]


def _aabb_corners(center: FloatArray, half: FloatArray) -> FloatArray:
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
    out: FloatArray = signs * half + center
    return out


class _Box(_Primitive):
    """A box of half sizes ``half`` centred at ``center``, rotated by ``yaw`` about z."""

    def __init__(self, center: FloatArray, half: FloatArray, yaw: float, key: int, color: FloatArray) -> None:
        self.center = center
        self.half = half
        c, s = math.cos(yaw), math.sin(yaw)
        self.R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # box -> world
        self.key = key
        self.color = color

    def corners(self) -> FloatArray:
        out: FloatArray = (_aabb_corners(np.zeros(3), self.half) @ self.R.T) + self.center
        return out

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        o_l = self.R.T @ (o - self.center)
        d_l = self.R.T @ d
        t_near = np.full(d.shape[1], -np.inf)
        t_far = np.full(d.shape[1], np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for a in range(3):
                inv = 1.0 / d_l[a]
                t1 = (-self.half[a] - o_l[a]) * inv
                t2 = (self.half[a] - o_l[a]) * inv
                np.maximum(t_near, np.minimum(t1, t2), out=t_near)
                np.minimum(t_far, np.maximum(t1, t2, out=t1), out=t_far)
        out: FloatArray = np.where((t_far >= t_near) & (t_near > 1e-9), t_near, np.inf)
        return out

    def surface(self, X: FloatArray, d: FloatArray) -> _Surface:
        p = self.R.T @ (X - self.center[:, None])
        rel = np.abs(p) / self.half[:, None]
        # the face: the axis of the largest |p| / half
        on_x = (rel[0] >= rel[1]) & (rel[0] >= rel[2])
        on_y = ~on_x & (rel[1] >= rel[2])
        on_z = ~on_x & ~on_y
        sign = np.sign(p)
        n_l = np.stack(
            [np.where(on_x, sign[0], 0.0), np.where(on_y, sign[1], 0.0), np.where(on_z, sign[2], 0.0)]
        )
        normal = self.R @ n_l
        tc = np.stack([np.where(on_x, p[1], p[0]), np.where(on_z, p[1], p[2])])
        face = on_y.astype(np.int64) + 2 * on_z + 3 * (n_l.sum(axis=0) > 0)
        return _Surface(_LIGHT @ normal, np.abs((normal * d).sum(axis=0)), tc, self._keys(p.shape[1], face))


class _Sphere(_Primitive):
    def __init__(self, center: FloatArray, radius: float, key: int, color: FloatArray) -> None:
        self.center = center
        self.radius = radius
        self.key = key
        self.color = color

    def corners(self) -> FloatArray:
        return _aabb_corners(self.center, np.full(3, self.radius))

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        oc = o - self.center
        a = (d * d).sum(axis=0)
        b = oc @ d
        c = float(oc @ oc) - self.radius**2
        disc = b * b - a * c
        ok = disc >= 0
        t = (-b - np.sqrt(np.where(ok, disc, 0.0))) / a
        out: FloatArray = np.where(ok & (t > 1e-9), t, np.inf)
        return out

    def surface(self, X: FloatArray, d: FloatArray) -> _Surface:
        p = X - self.center[:, None]  # 3-D texture coordinates: no parametrization seams
        normal = p / self.radius
        return _Surface(_LIGHT @ normal, np.abs((normal * d).sum(axis=0)), p, self._keys(p.shape[1]))


class _Cylinder(_Primitive):
    """A vertical solid cylinder of radius ``radius`` over ``z0 <= z <= z1`` at (x, y) ``xy``."""

    def __init__(
        self, xy: FloatArray, radius: float, z0: float, z1: float, key: int, color: FloatArray
    ) -> None:
        self.xy = xy
        self.radius = radius
        self.z0 = z0
        self.z1 = z1
        self.key = key
        self.color = color

    def corners(self) -> FloatArray:
        center = np.array([self.xy[0], self.xy[1], 0.5 * (self.z0 + self.z1)])
        return _aabb_corners(center, np.array([self.radius, self.radius, 0.5 * (self.z1 - self.z0)]))

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        r2 = self.radius**2
        ox, oy = o[0] - self.xy[0], o[1] - self.xy[1]
        dx, dy, dz = d[0], d[1], d[2]
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - r2
        disc = b * b - a * c
        ok = (disc >= 0) & (a > 1e-18)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = (-b - np.sqrt(np.where(ok, disc, 0.0))) / a
        z_side = o[2] + t_side * dz
        best = np.where(ok & (t_side > 1e-9) & (z_side >= self.z0) & (z_side <= self.z1), t_side, np.inf)
        for zc, above in ((self.z1, True), (self.z0, False)):
            if (o[2] > zc) != above or o[2] == zc:
                continue  # this cap faces away from the camera
            with np.errstate(divide="ignore", invalid="ignore"):
                t_cap = (zc - o[2]) / dz
            qx = ox + t_cap * dx
            qy = oy + t_cap * dy
            inside = (qx * qx + qy * qy <= r2) & (t_cap > 1e-9) & (t_cap < best)
            best = np.where(inside, t_cap, best)
        out: FloatArray = best
        return out

    def surface(self, X: FloatArray, d: FloatArray) -> _Surface:
        qx = X[0] - self.xy[0]
        qy = X[1] - self.xy[1]
        z = X[2]
        tol = 1e-7 * max(1.0, self.z1 - self.z0)
        top = np.abs(z - self.z1) < tol
        cap = top | (np.abs(z - self.z0) < tol)
        rq = np.maximum(np.hypot(qx, qy), 1e-12)
        nx = np.where(cap, 0.0, qx / rq)
        ny = np.where(cap, 0.0, qy / rq)
        nz = np.where(cap, np.where(top, 1.0, -1.0), 0.0)
        lambert = _LIGHT[0] * nx + _LIGHT[1] * ny + _LIGHT[2] * nz
        abs_nd = np.abs(nx * d[0] + ny * d[1] + nz * d[2])
        # side: unrolled (arc length, height); caps: (x, y)
        tc = np.stack([np.where(cap, qx, np.arctan2(qy, qx) * self.radius), np.where(cap, qy, z - self.z0)])
        face = cap.astype(np.int64) + top
        return _Surface(lambert, abs_nd, tc, self._keys(X.shape[1], face))


# --------------------------------------------------------------------------------------------
# ray casting


@dataclass
class _View:
    depth: FloatArray  # (H, W) camera-frame z, inf where nothing is hit
    image: NDArray[np.uint8]  # (H, W, 3) BGR
    cos_incidence: FloatArray  # (H, W) |cos| between the ray and the surface normal


def _pixel_rays(K: FloatArray, width: int, height: int, lens: Lens | None = None) -> FloatArray:
    """Every pixel's ray with z = 1: ``K^-1 [c, r, 1]`` undistorted through ``lens`` (the ray
    each pixel of a real lens sees), (3, H, W); NaN where the lens sees 90 deg or more off axis."""
    return pixel_rays(lens, K, width, height)


def _screen_rect(
    corners: FloatArray | None,
    T_world_cam: FloatArray,
    K: FloatArray,
    width: int,
    height: int,
    rays_cam: FloatArray | None = None,
) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (r0, r1, c0, c1) that holds the projection of the convex hull of
    ``corners``, or None when it is off screen. Conservative: the whole image when a corner is
    behind the camera. With ``rays_cam`` (a lens), the pixels whose rays fall in the hull's
    bounding box on the z = 1 plane (a pinhole projection keeps the hull convex)."""
    if corners is None:
        return 0, height, 0, width
    Xc = (corners - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    if Xc[:, 2].max() <= 1e-6:
        return None
    if Xc[:, 2].min() < 1e-3:
        return 0, height, 0, width
    if rays_cam is not None:
        x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
        m = (
            (rays_cam[0] >= x.min())
            & (rays_cam[0] <= x.max())
            & (rays_cam[1] >= y.min())
            & (rays_cam[1] <= y.max())
        )
        rows_hit, cols_hit = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        if not len(rows_hit):
            return None
        return (
            max(0, int(rows_hit[0]) - 1),
            min(height, int(rows_hit[-1]) + 2),
            max(0, int(cols_hit[0]) - 1),
            min(width, int(cols_hit[-1]) + 2),
        )
    u = K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2]
    v = K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]
    c0 = max(0, math.floor(u.min()) - 1)
    c1 = min(width, math.ceil(u.max()) + 2)
    r0 = max(0, math.floor(v.min()) - 1)
    r1 = min(height, math.ceil(v.max()) + 2)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def _render(
    prims: list[_Primitive],
    T_world_cam: FloatArray,
    *,
    K: FloatArray,
    rays_cam: FloatArray,
    ray_inv_norm: FloatArray,
    lens: bool = False,
) -> _View:
    """Ray-cast every pixel against every primitive and shade the nearest hit. ``rays_cam``
    (3, H, W) are the pixel rays with z = 1 (through the lens when ``lens``; pixels that have no
    such ray are (0, 0, 0) and hit nothing), ``ray_inv_norm`` (H, W) their inverse lengths."""
    height, width = rays_cam.shape[1:]
    n_px = height * width
    R = T_world_cam[:3, :3]
    o = T_world_cam[:3, 3].copy()
    d_world = (R @ rays_cam.reshape(3, n_px)).reshape(3, height, width)  # the camera z of o + t d is t
    t_best = np.full((height, width), np.inf)
    idx = np.full((height, width), -1, dtype=np.int16)
    for k, prim in enumerate(prims):
        rect = _screen_rect(prim.corners(), T_world_cam, K, width, height, rays_cam if lens else None)
        if rect is None:
            continue
        r0, r1, c0, c1 = rect
        t = prim.intersect(o, d_world[:, r0:r1, c0:c1].reshape(3, -1)).reshape(r1 - r0, c1 - c0)
        tb = t_best[r0:r1, c0:c1]
        closer = t < tb
        tb[closer] = t[closer]
        idx[r0:r1, c0:c1][closer] = k
    # shade primitive by primitive over the pixels sorted by what they hit (contiguous slices)
    idx_flat = idx.ravel()
    order = np.argsort(idx_flat, kind="stable")
    counts = np.bincount(idx_flat.astype(np.int64) + 1, minlength=len(prims) + 1)
    d_s = d_world.reshape(3, n_px)[:, order]
    t_s = t_best.ravel()[order]
    inv_s = ray_inv_norm.ravel()[order]
    shade_s = np.zeros(n_px)
    color_s = np.zeros((3, n_px))
    cos_s = np.zeros(n_px)
    start = int(counts[0])  # misses (none inside a closed room) come first
    for k, prim in enumerate(prims):
        stop = start + int(counts[k + 1])
        if stop == start:
            continue
        d = d_s[:, start:stop]
        X = t_s[start:stop] * d
        X += o[:, None]
        srf = prim.surface(X, d)
        # the pixel's size on the surface: range / fx, stretched by 1 / cos(incidence)
        cos = np.maximum(srf.abs_nd * inv_s[start:stop], _AA_MIN_COS)
        footprint = t_s[start:stop] * (1.0 / K[0, 0]) / (inv_s[start:stop] * cos)
        shade = _value_noise(srf.tc, srf.keys, footprint)
        shade *= 0.78
        shade += 0.22
        shade *= 0.5 + 0.5 * np.clip(srf.lambert, 0.0, 1.0)
        shade_s[start:stop] = shade
        color_s[:, start:stop] = prim.color[:, None]
        cos_s[start:stop] = srf.abs_nd
        start = stop
    color_s *= shade_s * 255.0
    color = np.empty((3, n_px))
    color[:, order] = color_s
    cos_inc = np.empty(n_px)
    cos_inc[order] = cos_s
    np.clip(color, 0.0, 255.0, out=color)
    sharp = np.ascontiguousarray(np.rint(color).astype(np.uint8).reshape(3, height, width).transpose(1, 2, 0))
    # a slight lens blur, as real optics give (also tames aliasing of the finest texture cells)
    img = np.asarray(cv2.GaussianBlur(sharp, (3, 3), 0.6), dtype=np.uint8)
    return _View(depth=t_best, image=img, cos_incidence=cos_inc.reshape(height, width) * ray_inv_norm)


# --------------------------------------------------------------------------------------------
# rigs and object layouts


def _look_rotation(forward: FloatArray, roll: float = 0.0) -> FloatArray:
    """``R_world_cam`` of an OpenCV camera (z forward, x right, y down) looking along ``forward``
    in a z-up world, then rolled by ``roll`` radians about its optical axis."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    if np.linalg.norm(x) < 1e-6:  # looking straight up or down
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    R_roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out: FloatArray = np.stack([x, y, z], axis=1) @ R_roll
    return out


def _pose(R: FloatArray, t: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _direction(azimuth: float, pitch_down: float) -> FloatArray:
    """Unit vector at ``azimuth`` (rad, from +x towards +y) tilted down by ``pitch_down`` (rad)."""
    cp = math.cos(pitch_down)
    return np.array([cp * math.cos(azimuth), cp * math.sin(azimuth), -math.sin(pitch_down)])


def _deg(rng: np.random.Generator, lo: float, hi: float) -> float:
    return math.radians(float(rng.uniform(lo, hi)))


@dataclass
class _Layout:
    """The fixed part of a rig: the room, the camera poses in the world and where objects go."""

    room_lo: FloatArray
    room_hi: FloatArray
    T_world_cams: list[FloatArray]
    # object footprints to draw each frame: (x, y, max footprint radius, max height)
    slots: list[tuple[float, float, float, float]]
    place_jitter: float  # random shift of each slot per frame (m)
    description: str


def _inward_layout(n: int, rng: np.random.Generator, spacing_deg: float | None = None) -> _Layout:
    centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])
    half = np.array([rng.uniform(4.6, 5.2), rng.uniform(4.6, 5.2)])
    height = float(rng.uniform(2.6, 3.0))
    radius = float(rng.uniform(2.0, 2.5))
    span = _deg(rng, 120.0, 180.0)
    if spacing_deg is not None:
        span = math.radians(spacing_deg) * (n - 1)
    a0 = float(rng.uniform(0.0, 2.0 * math.pi))
    target_z = float(rng.uniform(0.0, 0.15))
    poses = []
    for k in range(n):
        az = a0 + span * (k / (n - 1) - 0.5) + _deg(rng, -3.0, 3.0)
        r = radius + float(rng.uniform(-0.1, 0.1))
        eye = np.array([centre[0] + r * math.cos(az), centre[1] + r * math.sin(az), rng.uniform(1.2, 1.6)])
        target = np.array([centre[0], centre[1], target_z]) + rng.normal(0.0, 0.06, size=3)
        poses.append(_pose(_look_rotation(target - eye, _deg(rng, -2.0, 2.0)), eye))
    # a cluster of objects within ~0.9 m of the centre (one in the middle, n_ring around it), low
    # enough that cameras on opposite sides still share much of the floor and the tops
    slots: list[tuple[float, float, float, float]] = [(float(centre[0]), float(centre[1]), 0.26, 0.5)]
    rot = float(rng.uniform(0.0, 2.0 * math.pi))
    n_ring = 5
    for j in range(n_ring):
        a = rot + j * 2.0 * math.pi / n_ring
        slots.append((centre[0] + 0.65 * math.cos(a), centre[1] + 0.65 * math.sin(a), 0.2, 0.5))
    return _Layout(
        room_lo=np.array([centre[0] - half[0], centre[1] - half[1], 0.0]),
        room_hi=np.array([centre[0] + half[0], centre[1] + half[1], height]),
        T_world_cams=poses,
        slots=slots,
        place_jitter=0.08,
        description=(
            f"inward rig: {n} cameras on a {math.degrees(span):.0f} deg arc of radius {radius:.2f} m "
            "looking at a cluster of boxes, spheres and cylinders"
        ),
    )


def _bar_layout(n: int, rng: np.random.Generator) -> _Layout:
    spacing = float(rng.uniform(0.2, 0.3))
    bar_z = float(rng.uniform(1.1, 1.5))
    pitch = _deg(rng, 5.0, 12.0)
    back = float(rng.uniform(4.5, 5.5))
    half_x = float(rng.uniform(3.0, 4.0))
    poses = []
    for k in range(n):
        x = (k - (n - 1) / 2.0) * spacing
        az = math.pi / 2.0 + _deg(rng, -5.0, 5.0)
        forward = _direction(az, pitch + _deg(rng, -5.0, 5.0))
        poses.append(_pose(_look_rotation(forward, _deg(rng, -1.5, 1.5)), np.array([x, 0.0, bar_z])))
    # objects 1-4 m in front, spread across the (widening) field of view
    slots: list[tuple[float, float, float, float]] = []
    for y, xs in (
        (1.3, (-0.45, 0.45)),
        (2.1, (-0.9, 0.0, 0.9)),
        (3.0, (-1.3, -0.2, 0.9)),
        (3.8, (-0.7, 0.6)),
    ):
        for x in xs:
            slots.append((x, y, 0.16 + 0.05 * y, 0.5 + 0.3 * y))
    return _Layout(
        room_lo=np.array([-half_x, -1.5, 0.0]),
        room_hi=np.array([half_x, back, float(rng.uniform(2.6, 3.0))]),
        T_world_cams=poses,
        slots=slots,
        place_jitter=0.15,
        description=(
            f"bar rig: {n} forward-facing cameras {spacing:.3f} m apart on a horizontal bar, "
            f"objects 1-4 m in front of a back wall {back:.2f} m away"
        ),
    )


def _outward_layout(n: int, rng: np.random.Generator) -> _Layout:
    half = np.array([rng.uniform(2.6, 3.4), rng.uniform(2.6, 3.4)])
    height = float(rng.uniform(2.6, 3.0))
    centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)])
    radius = float(rng.uniform(0.1, 0.2))
    cam_z = float(rng.uniform(1.2, 1.5))
    step = _deg(rng, 40.0, 45.0)
    a0 = float(rng.uniform(0.0, 2.0 * math.pi))
    pitch = _deg(rng, 10.0, 16.0)
    poses = []
    azimuths = []
    for k in range(n):
        az = a0 + k * step + _deg(rng, -1.5, 1.5)
        azimuths.append(az)
        eye = np.array([centre[0] + radius * math.cos(az), centre[1] + radius * math.sin(az), cam_z])
        forward = _direction(az + _deg(rng, -1.0, 1.0), pitch + _deg(rng, -2.0, 2.0))
        poses.append(_pose(_look_rotation(forward, _deg(rng, -1.5, 1.5)), eye))
    # furniture along the walls: two or three pieces in every camera's view
    slots: list[tuple[float, float, float, float]] = []
    lo = np.array([centre[0] - half[0], centre[1] - half[1]])
    hi = np.array([centre[0] + half[0], centre[1] + half[1]])
    for az in azimuths:
        for off_deg in (-17.0, 0.0, 17.0):
            a = az + math.radians(off_deg) + _deg(rng, -3.0, 3.0)
            u = np.array([math.cos(a), math.sin(a)])
            with np.errstate(divide="ignore"):
                wall = min(
                    float(np.min(np.where(u > 0, (hi - centre) / np.maximum(u, 1e-12), np.inf))),
                    float(np.min(np.where(u < 0, (lo - centre) / np.minimum(u, -1e-12), np.inf))),
                )
            dist = max(1.2, wall - float(rng.uniform(0.55, 1.1)))
            p = centre + dist * u
            slots.append((float(p[0]), float(p[1]), 0.3, 1.4))
    return _Layout(
        room_lo=np.array([lo[0], lo[1], 0.0]),
        room_hi=np.array([hi[0], hi[1], height]),
        T_world_cams=poses,
        slots=slots,
        place_jitter=0.1,
        description=(
            f"outward rig: {n} cameras on a ring of radius {radius:.2f} m, yaw step "
            f"{math.degrees(step):.1f} deg, in a furnished room"
        ),
    )


def _random_color(rng: np.random.Generator) -> FloatArray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(70, 200), rng.uniform(190, 255)]]], dtype=np.uint8)
    out: FloatArray = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float64) / 255.0
    return out


def _objects(layout: _Layout, rng: np.random.Generator, key0: int) -> list[_Primitive]:
    """One frame's objects: each slot gets a box, a sphere or a cylinder (up to a quarter of the
    slots, ~12 % on average, stay empty)."""
    prims: list[_Primitive] = []
    n_slots = len(layout.slots)
    empty = set(rng.choice(n_slots, size=min(int(rng.binomial(n_slots, 0.12)), n_slots // 4), replace=False))
    for n, (x, y, size, max_h) in enumerate(layout.slots):
        if n in empty:
            continue
        xy = np.array([x, y]) + rng.normal(0.0, layout.place_jitter, size=2)
        key = key0 + n
        color = _random_color(rng)
        kind = rng.choice(3, p=[0.5, 0.25, 0.25])
        if kind == 0:
            half = np.array([rng.uniform(0.45, 1.0) * size, rng.uniform(0.45, 1.0) * size, 0.0])
            half[2] = 0.5 * rng.uniform(0.25, 1.0) * max_h
            center = np.array([xy[0], xy[1], half[2]])
            prims.append(_Box(center, half, float(rng.uniform(0, math.pi / 2)), key, color))
        elif kind == 1:
            r = float(rng.uniform(0.55, 1.0) * size)
            z = r if rng.uniform() < 0.5 else float(rng.uniform(r, max(r, max_h - r)))
            prims.append(_Sphere(np.array([xy[0], xy[1], z]), r, key, color))
        else:
            r = float(rng.uniform(0.4, 0.9) * size)
            prims.append(_Cylinder(xy, r, 0.0, float(rng.uniform(0.35, 1.0) * max_h), key, color))
    return prims


# --------------------------------------------------------------------------------------------
# public entry point


def _check(opts: SyntheticOptions) -> None:
    if opts.kind not in _KINDS:
        raise ValueError(f"kind: expected one of {list(_KINDS)}, got {opts.kind!r}")
    if opts.n_cameras < 2:
        raise ValueError(f"n_cameras: expected at least 2, got {opts.n_cameras}")
    if opts.n_frames < 1:
        raise ValueError(f"n_frames: expected at least 1, got {opts.n_frames}")
    if opts.width < 16 or opts.height < 16:
        raise ValueError(f"width, height: expected at least 16 pixels, got {opts.width}x{opts.height}")
    if not opts.fx > 0:
        raise ValueError(f"fx: expected a positive focal length, got {opts.fx}")
    if opts.fov_deg is not None and not 10.0 <= opts.fov_deg <= 150.0:
        raise ValueError(f"fov_deg: expected 10-150 degrees, got {opts.fov_deg}")
    if opts.spacing_deg is not None and not 0.0 < opts.spacing_deg * (opts.n_cameras - 1) <= 360.0:
        raise ValueError(
            f"spacing_deg: expected the cameras to span at most 360 degrees, got {opts.spacing_deg}"
        )
    for name, vals in (("depth_gains", opts.depth_gains), ("depth_offsets_m", opts.depth_offsets_m)):
        if vals and len(vals) != opts.n_cameras:
            raise ValueError(f"{name}: expected one value per camera ({opts.n_cameras}), got {len(vals)}")
    if any(not g > 0 for g in opts.depth_gains):
        raise ValueError(f"depth_gains: expected positive numbers, got {list(opts.depth_gains)}")
    if not 0.0 <= opts.speckle_fraction < 0.5:
        raise ValueError(f"speckle_fraction: expected 0 to 0.5, got {opts.speckle_fraction}")
    check_artefacts(opts.artefacts)
    if not opts.max_range_m > 0 or not opts.depth_scale > 0:
        raise ValueError("max_range_m and depth_scale: expected positive numbers")
    if opts.prior_rot_deg < 0 or opts.prior_trans_m < 0:
        raise ValueError("prior_rot_deg and prior_trans_m: expected non-negative numbers")


@dataclass
class _RigSetup:
    """The fixed part of a synthetic rig: layout, room, intrinsics, truth and priors."""

    opts: SyntheticOptions
    layout: _Layout
    room: list[_Primitive]
    K: FloatArray
    ids: list[str]
    ground_truth: dict[str, FloatArray]
    priors: dict[str, FloatArray]
    rays_cam: FloatArray
    ray_inv_norm: FloatArray
    rng_rig: np.random.Generator
    rng_noise: np.random.Generator
    rng_art: np.random.Generator
    artefacts: tuple[str, ...]
    patterns: list[FloatArray | None]  # "correlated": each camera's fixed relative depth error
    lens: Lens | None = None
    depth_sensor: DepthSensor | None = None
    depth_rays: FloatArray | None = None  # the depth sensor's pixel rays (z = 1), with their inverse norms
    depth_inv_norm: FloatArray | None = None


def _setup(opts: SyntheticOptions) -> _RigSetup:
    _check(opts)
    rng_rig, rng_prior, rng_noise, rng_art = np.random.default_rng(opts.seed).spawn(4)
    n = opts.n_cameras
    if opts.kind == "inward":
        layout = _inward_layout(n, rng_rig, opts.spacing_deg)
    else:
        layout = {"bar": _bar_layout, "outward": _outward_layout}[opts.kind](n, rng_rig)
    artefacts = check_artefacts(opts.artefacts)
    if "far" in artefacts:
        # far walls: the room grows about the cameras until its walls are 4-8 m away
        centre = 0.5 * (layout.room_lo + layout.room_hi)
        centre[2] = 0.0
        reach = float(rng_art.uniform(6.5, 8.0))
        half = 0.5 * (layout.room_hi - layout.room_lo)
        grow = np.array([max(1.0, reach / max(half[0], 1e-6)), max(1.0, reach / max(half[1], 1e-6)), 1.0])
        layout.room_lo = centre + (layout.room_lo - centre) * grow
        layout.room_hi = centre + (layout.room_hi - centre) * grow
    patterns = [
        fixed_pattern((opts.height, opts.width), opts.fixed_pattern, rng_art)
        if "correlated" in artefacts
        else None
        for _ in range(n)
    ]
    room_colors = np.stack([_random_color(rng_rig) for _ in range(6)])
    room = _room_faces(layout.room_lo, layout.room_hi, room_colors)
    K = np.array(
        [
            [opts.focal, 0.0, (opts.width - 1) / 2.0],
            [0.0, opts.focal, (opts.height - 1) / 2.0],
            [0.0, 0.0, 1.0],
        ]
    )
    ids = [f"c{k}" for k in range(n)]
    T_ref_world = invert(layout.T_world_cams[0])
    ground_truth = {cid: T_ref_world @ T for cid, T in zip(ids, layout.T_world_cams, strict=True)}
    ground_truth[ids[0]] = np.eye(4)
    priors = {ids[0]: np.eye(4)}
    for cid in ids[1:]:
        priors[cid] = perturb(ground_truth[cid], opts.prior_rot_deg, opts.prior_trans_m, rng_prior)
    lens = opts.lens
    if lens is not None:
        check_lens(lens, K, opts.width, opts.height, "dist")
    rays_cam = np.nan_to_num(_pixel_rays(K, opts.width, opts.height, lens), nan=0.0)
    sensor = None
    depth_rays = depth_inv = None
    if opts.depth_sensor_m is not None:
        f_d = opts.focal * opts.depth_sensor_focal
        K_d = np.array(
            [[f_d, 0.0, (opts.width - 1) / 2.0], [0.0, f_d, (opts.height - 1) / 2.0], [0.0, 0.0, 1.0]]
        )
        T_cd = np.eye(4)
        T_cd[:3, 3] = opts.depth_sensor_m
        sensor = DepthSensor(width=opts.width, height=opts.height, K=K_d, lens=None, T_color_depth=T_cd)
        depth_rays = _pixel_rays(K_d, opts.width, opts.height)
        depth_inv = 1.0 / np.linalg.norm(depth_rays, axis=0)
    with np.errstate(divide="ignore"):
        inv_norm = np.where(rays_cam[2] > 0, 1.0 / np.linalg.norm(rays_cam, axis=0), 0.0)
    return _RigSetup(
        opts=opts,
        layout=layout,
        room=room,
        K=K,
        ids=ids,
        ground_truth=ground_truth,
        priors=priors,
        rays_cam=rays_cam,
        ray_inv_norm=inv_norm,
        lens=lens,
        depth_sensor=sensor,
        depth_rays=depth_rays,
        depth_inv_norm=depth_inv,
        rng_rig=rng_rig,
        rng_noise=rng_noise,
        rng_art=rng_art,
        artefacts=artefacts,
        patterns=patterns,
    )


def _render_frame(
    rig: _RigSetup,
    f: int,
    T_world_cams: list[FloatArray],
    pool: ThreadPoolExecutor,
    t: float,
    objects: list[_Primitive] | None = None,
) -> Frame:
    """Frame ``f``: fresh objects (or ``objects``, a static scene's), every camera rendered from
    ``T_world_cams``, then noise."""
    opts = rig.opts
    if objects is None:
        objects = _objects(rig.layout, rig.rng_rig, key0=100 * (f + 1))
    prims = [*rig.room, *objects]
    render = partial(
        _render,
        prims,
        K=rig.K,
        rays_cam=rig.rays_cam,
        ray_inv_norm=rig.ray_inv_norm,
        lens=rig.lens is not None,
    )
    views = list(pool.map(render, T_world_cams))
    depth_views = views
    sensor = rig.depth_sensor
    if sensor is not None and rig.depth_rays is not None and rig.depth_inv_norm is not None:
        render_d = partial(
            _render, prims, K=sensor.K, rays_cam=rig.depth_rays, ray_inv_norm=rig.depth_inv_norm
        )
        depth_views = list(pool.map(render_d, [T @ sensor.T_color_depth for T in T_world_cams]))
    images: dict[str, NDArray[np.uint8]] = {}
    depths: dict[str, FloatArray] = {}
    art = rig.artefacts
    max_range = max(opts.max_range_m, 8.5) if "far" in art else opts.max_range_m
    gains = opts.depth_gains or (1.0,) * len(rig.ids)
    offsets = opts.depth_offsets_m or (0.0,) * len(rig.ids)
    for c, (cid, view, dview) in enumerate(zip(rig.ids, views, depth_views, strict=True)):
        z = dview.depth
        valid = np.isfinite(z) & (z > 0) & (z <= max_range)
        z = np.where(valid, z, 0.0)
        noise = rig.rng_noise.standard_normal(z.shape)  # always drawn: the stream never depends on hits
        pattern = rig.patterns[c]
        if pattern is not None:
            z = z * (1.0 + pattern)
            if opts.correlated_noise:
                noise = correlated_noise(z.shape, rig.rng_art)
        sigma = depth_noise_sigma(z)
        if opts.depth_gains or opts.depth_offsets_m:  # the sensor's own scale and offset
            z = np.where(valid, gains[c] * z + offsets[c], 0.0)
        if opts.depth_noise:
            z = np.where(valid, z + noise * sigma, 0.0)
            z[(dview.cos_incidence < _GRAZING_COS) | (z <= 0) | (z > max_range)] = 0.0
        if "edges" in art:
            z = occlusion_edges(z, rig.rng_art)
        if "holes" in art:
            z = missing_regions(z, rig.rng_art)
        if "speckle" in art:
            z = speckle(z, opts.speckle_fraction, rig.rng_art)
        images[cid] = low_texture(view.image, rig.rng_art) if "lowtex" in art else view.image
        depths[cid] = z
    return Frame(t=t, images=images, depths=depths)


def _scene(rig: _RigSetup, frames: list[Frame], ground_truth: dict[str, FloatArray]) -> Scene:
    opts = rig.opts
    noise_text = "with structured-light depth noise" if opts.depth_noise else "noise-free depth"
    if rig.artefacts:
        noise_text += ", sensor artefacts: " + ", ".join(rig.artefacts)
    truth: dict[str, object] = {}
    if opts.depth_gains or opts.depth_offsets_m:  # for evaluation only, like the ground truth
        truth["depth_gains_truth"] = list(opts.depth_gains or (1.0,) * len(rig.ids))
        truth["depth_offsets_truth_m"] = list(opts.depth_offsets_m or (0.0,) * len(rig.ids))
    return Scene(
        reference=rig.ids[0],
        depth_scale=float(opts.depth_scale),
        cameras=[
            Camera(
                id=cid,
                width=opts.width,
                height=opts.height,
                K=rig.K.copy(),
                dist=None if rig.lens is None else np.array(rig.lens.coeffs),
                dist_model=opts.dist_model if rig.lens is not None else "radtan",
                depth=rig.depth_sensor,
            )
            for cid in rig.ids
        ],
        frames=frames,
        priors=dict(rig.priors),
        ground_truth=ground_truth,
        extra={
            "description": (
                f"synthetic {rig.layout.description}; {len(frames)} frame(s) at {opts.width}x{opts.height}, "
                f"fx={opts.focal:g}, {noise_text}, seed {opts.seed}"
            ),
            **truth,
        },
    )


def _workers(n: int) -> int:
    return max(1, min(n, os.cpu_count() or 1, 8))


def make_rig(opts: SyntheticOptions) -> Scene:
    """Generate a synthetic rig: cameras ``c0..c{n-1}`` (``c0`` is the reference), ``n_frames``
    synchronized RGB-D captures, ground-truth ``T_ref_cam`` and priors perturbed from it by
    exactly ``prior_rot_deg`` / ``prior_trans_m``. Depth is float metres (``write_scene``
    quantizes it to ``depth_scale`` when saving)."""
    rig = _setup(opts)
    # rendering is pure numpy (which releases the GIL), so the cameras of a frame render in
    # parallel threads; the noise is drawn afterwards in camera order, which keeps it deterministic
    with ThreadPoolExecutor(max_workers=_workers(opts.n_cameras)) as pool:
        frames = [
            _render_frame(rig, f, rig.layout.T_world_cams, pool, float(f)) for f in range(opts.n_frames)
        ]
    return _scene(rig, frames, dict(rig.ground_truth))


@dataclass(frozen=True)
class Knock:
    """Camera ``camera`` knocked before batch ``batch``: rotated by ``rot_deg`` about a random axis
    and shifted by ``trans_m`` in a random direction (in its own axes), and left there."""

    camera: str
    batch: int
    rot_deg: float = 2.0
    trans_m: float = 0.03
    seed: int = 0


class SyntheticStream:
    """A still (or knocked) rig filmed batch after batch: :meth:`scene` holds the cameras, priors
    and the truth at the start (no frames); :meth:`batch` renders batch ``k`` (one frame, fresh
    objects and noise) and returns it with the ground truth in force at that batch. Batches must
    be asked for in order."""

    def __init__(self, opts: SyntheticOptions, knocks: tuple[Knock, ...] = ()) -> None:
        self.rig = _setup(opts)
        self.knocks = knocks
        self._next = 0
        self._T_world_cams = list(self.rig.layout.T_world_cams)
        self._pool = ThreadPoolExecutor(max_workers=_workers(opts.n_cameras))
        for k in knocks:
            if k.camera not in self.rig.ids:
                raise ValueError(f"knocks: unknown camera {k.camera!r}")

    def scene(self) -> Scene:
        return _scene(self.rig, [], dict(self.rig.ground_truth))

    def ground_truth(self) -> dict[str, FloatArray]:
        T_ref_world = invert(self._T_world_cams[0])
        return {cid: T_ref_world @ T for cid, T in zip(self.rig.ids, self._T_world_cams, strict=True)}

    def batch(self, k: int) -> tuple[Frame, dict[str, FloatArray]]:
        if k != self._next:
            raise ValueError(f"batch: expected index {self._next}, got {k}")
        for kn in self.knocks:
            if kn.batch == k:
                c = self.rig.ids.index(kn.camera)
                delta = perturb(np.eye(4), kn.rot_deg, kn.trans_m, np.random.default_rng(kn.seed))
                self._T_world_cams[c] = self._T_world_cams[c] @ delta
        frame = _render_frame(self.rig, k, self._T_world_cams, self._pool, float(k))
        self._next += 1
        return frame, self.ground_truth()

    def close(self) -> None:
        self._pool.shutdown()
