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

World frame: z up, floor at z = 0. Textures are blocky 3-D value noise (a hash of the cell index
at 4, 12 and 40 cm) of the hit point in the object's own frame, times a per-object colour and a
Lambertian shading by the surface normal: a function of the surface point and the object only, so
every camera sees the same texture on the same surface. Depth is the z of the hit point in the
camera frame (0 where nothing is hit or beyond ``max_range_m``), optionally with structured-light
noise (:func:`depth_noise_sigma`) and dropped grazing-incidence pixels.

Everything random comes from ``np.random.default_rng(seed)``, split into independent streams for
the rig and objects, the priors and the depth noise: the same seed with ``depth_noise`` on or off
gives the same geometry and images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import FloatArray, invert, perturb
from gmac_graph.scene import Camera, Frame, Scene

RigKind = Literal["inward", "bar", "outward"]
IntArray = NDArray[np.int64]

_KINDS: tuple[str, ...] = ("inward", "bar", "outward")
_NOISE_SIGMA0_M = 0.0012
_NOISE_SIGMA2_M = 0.0019  # per m^2 of (z - 0.4 m)
_NOISE_Z0_M = 0.4
_GRAZING_COS = 0.1
_LIGHT = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
# (cell size m, weight, grid offset in cells) of the value-noise octaves
_OCTAVES: tuple[tuple[float, float, float], ...] = ((0.04, 0.30, 0.31), (0.12, 0.35, 0.57), (0.40, 0.35, 0.13))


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


def depth_noise_sigma(z: FloatArray) -> FloatArray:
    """Standard deviation (m) of the structured-light depth noise at depth ``z`` (m):
    ``1.2 mm + 1.9 mm * (z - 0.4 m)^2``."""
    zz = np.asarray(z, dtype=np.float64)
    out: FloatArray = _NOISE_SIGMA0_M + _NOISE_SIGMA2_M * (zz - _NOISE_Z0_M) ** 2
    return out


# --------------------------------------------------------------------------------------------
# texture


def _hash_cells(cells: IntArray, key: int) -> FloatArray:
    """Hash integer cell indices (M, 3) with an object key to uniform values in [0, 1)."""
    u = cells.astype(np.uint64)
    h = (
        u[:, 0] * np.uint64(0x9E3779B97F4A7C15)
        ^ u[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
        ^ u[:, 2] * np.uint64(0x165667B19E3779F9)
        ^ np.uint64((key * 0x27D4EB2F165667C5) & 0xFFFFFFFFFFFFFFFF)
    )
    # splitmix64 finalizer
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    out: FloatArray = (h >> np.uint64(11)).astype(np.float64) * (1.0 / 2.0**53)
    return out


def _value_noise(P: FloatArray, key: int) -> FloatArray:
    """Blocky multi-scale value noise of texture coordinates ``P`` (M, 3) in metres, in [0, 1]."""
    out = np.zeros(P.shape[0])
    for n, (size, weight, offset) in enumerate(_OCTAVES):
        cells = np.floor(P / size + offset).astype(np.int64)
        out += weight * _hash_cells(cells, key * 7 + n)
    # stretch the contrast (a sum of octaves clusters around 0.5)
    stretched: FloatArray = np.clip((out - 0.5) * 1.8 + 0.5, 0.0, 1.0)
    return stretched


# --------------------------------------------------------------------------------------------
# primitives (world frame); ray directions need not be unit vectors, t is in units of |d|


class _Primitive:
    """A textured solid. ``intersect`` gives the ray parameter of the first hit (inf: none);
    ``surface`` gives world normals, texture coordinates and face indices at hit points."""

    key: int
    colors: FloatArray  # (n_faces, 3) BGR in [0, 1]

    def corners(self) -> FloatArray | None:
        """World corners (8, 3) of a bounding box, or None when the primitive may fill the image."""
        return None

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        raise NotImplementedError

    def surface(self, X: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
        raise NotImplementedError


def _box_faces(p: FloatArray, half: FloatArray) -> tuple[IntArray, FloatArray]:
    """Axis and sign of the box face nearest each local point (M, 3)."""
    axis = np.argmax(np.abs(p) / half, axis=1)
    sign = np.sign(p[np.arange(p.shape[0]), axis])
    sign[sign == 0] = 1.0
    return axis.astype(np.int64), sign


def _planar_texcoords(p: FloatArray, axis: IntArray, face: IntArray) -> FloatArray:
    """Texture coordinates on axis-aligned faces: the in-plane coordinates, with the coordinate
    along the normal replaced by a per-face constant (so cells never straddle the face plane)."""
    tc = p.copy()
    tc[np.arange(p.shape[0]), axis] = 0.731 + 1.913 * face
    return tc


class _Room(_Primitive):
    """The interior of an axis-aligned box; rays start inside it."""

    def __init__(self, lo: FloatArray, hi: FloatArray, key: int, colors: FloatArray) -> None:
        self.lo = lo
        self.hi = hi
        self.key = key
        self.colors = colors

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t_hi = (self.hi - o) / d
            t_lo = (self.lo - o) / d
        tt = np.where(d > 0, t_hi, np.where(d < 0, t_lo, np.inf))
        out: FloatArray = tt.min(axis=1)
        return out

    def surface(self, X: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
        dist = np.concatenate([X - self.lo, self.hi - X], axis=1)  # (M, 6)
        face = np.argmin(dist, axis=1).astype(np.int64)
        axis = face % 3
        normal = np.zeros_like(X)
        normal[np.arange(X.shape[0]), axis] = np.where(face < 3, 1.0, -1.0)  # pointing inward
        return normal, _planar_texcoords(X, axis, face), face


class _Box(_Primitive):
    """A box of half sizes ``half`` centred at ``center``, rotated by ``yaw`` about z."""

    def __init__(self, center: FloatArray, half: FloatArray, yaw: float, key: int, color: FloatArray) -> None:
        self.center = center
        self.half = half
        c, s = math.cos(yaw), math.sin(yaw)
        self.R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # box -> world
        self.key = key
        self.colors = color[None, :]

    def corners(self) -> FloatArray:
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        out: FloatArray = (signs * self.half) @ self.R.T + self.center
        return out

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        o_l = self.R.T @ (o - self.center)
        d_l = d @ self.R
        d_l = np.where(np.abs(d_l) < 1e-12, 1e-12, d_l)
        inv = 1.0 / d_l
        t1 = (-self.half - o_l) * inv
        t2 = (self.half - o_l) * inv
        t_near = np.minimum(t1, t2).max(axis=1)
        t_far = np.maximum(t1, t2).min(axis=1)
        hit = (t_far >= t_near) & (t_near > 1e-9)
        out: FloatArray = np.where(hit, t_near, np.inf)
        return out

    def surface(self, X: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
        p = (X - self.center) @ self.R
        axis, sign = _box_faces(p, self.half)
        n_l = np.zeros_like(p)
        n_l[np.arange(p.shape[0]), axis] = sign
        face = axis + 3 * (sign > 0)
        return n_l @ self.R.T, _planar_texcoords(p, axis, face), np.zeros(p.shape[0], dtype=np.int64)


class _Sphere(_Primitive):
    def __init__(self, center: FloatArray, radius: float, key: int, color: FloatArray) -> None:
        self.center = center
        self.radius = radius
        self.key = key
        self.colors = color[None, :]

    def corners(self) -> FloatArray:
        return _Box(self.center, np.full(3, self.radius), 0.0, 0, self.colors[0]).corners()

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        oc = o - self.center
        a = np.einsum("ij,ij->i", d, d)
        b = d @ oc
        c = float(oc @ oc) - self.radius**2
        disc = b * b - a * c
        ok = disc >= 0
        t = (-b - np.sqrt(np.where(ok, disc, 0.0))) / a
        out: FloatArray = np.where(ok & (t > 1e-9), t, np.inf)
        return out

    def surface(self, X: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
        p = X - self.center
        return p / self.radius, p, np.zeros(p.shape[0], dtype=np.int64)


class _Cylinder(_Primitive):
    """A vertical solid cylinder of radius ``radius`` over ``z0 <= z <= z1`` at (x, y) ``xy``."""

    def __init__(self, xy: FloatArray, radius: float, z0: float, z1: float, key: int, color: FloatArray) -> None:
        self.xy = xy
        self.radius = radius
        self.z0 = z0
        self.z1 = z1
        self.key = key
        self.colors = color[None, :]

    def corners(self) -> FloatArray:
        center = np.array([self.xy[0], self.xy[1], 0.5 * (self.z0 + self.z1)])
        half = np.array([self.radius, self.radius, 0.5 * (self.z1 - self.z0)])
        return _Box(center, half, 0.0, 0, self.colors[0]).corners()

    def intersect(self, o: FloatArray, d: FloatArray) -> FloatArray:
        r2 = self.radius**2
        oc = o[:2] - self.xy
        dxy = d[:, :2]
        a = np.einsum("ij,ij->i", dxy, dxy)
        b = dxy @ oc
        c = float(oc @ oc) - r2
        disc = b * b - a * c
        ok = (disc >= 0) & (a > 1e-18)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = (-b - np.sqrt(np.where(ok, disc, 0.0))) / a
        z_side = o[2] + t_side * d[:, 2]
        best = np.where(ok & (t_side > 1e-9) & (z_side >= self.z0) & (z_side <= self.z1), t_side, np.inf)
        for zc, above in ((self.z1, True), (self.z0, False)):
            if (o[2] > zc) != above or o[2] == zc:
                continue  # this cap faces away from the camera
            with np.errstate(divide="ignore", invalid="ignore"):
                t_cap = (zc - o[2]) / d[:, 2]
            q = oc + t_cap[:, None] * dxy
            inside = (np.einsum("ij,ij->i", q, q) <= r2) & (t_cap > 1e-9)
            best = np.where(inside & (t_cap < best), t_cap, best)
        out: FloatArray = best
        return out

    def surface(self, X: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
        q = X[:, :2] - self.xy
        z = X[:, 2]
        h = self.z1 - self.z0
        tol = 1e-7 * max(1.0, h)
        top = np.abs(z - self.z1) < tol
        bottom = np.abs(z - self.z0) < tol
        cap = top | bottom
        normal = np.zeros_like(X)
        rq = np.maximum(np.linalg.norm(q, axis=1), 1e-12)
        normal[:, :2] = q / rq[:, None]
        normal[cap] = 0.0
        normal[top, 2] = 1.0
        normal[bottom, 2] = -1.0
        tc = np.empty_like(X)
        # side: unrolled (arc length, height); caps: (x, y) with a per-cap constant
        tc[:, 0] = np.arctan2(q[:, 1], q[:, 0]) * self.radius
        tc[:, 1] = z - self.z0
        tc[:, 2] = 0.377
        tc[cap, 0] = q[cap, 0]
        tc[cap, 1] = q[cap, 1]
        tc[cap, 2] = np.where(top[cap], 2.111, 4.222)
        return normal, tc, np.zeros(X.shape[0], dtype=np.int64)


# --------------------------------------------------------------------------------------------
# ray casting


@dataclass
class _View:
    depth: FloatArray  # (H, W) camera-frame z, inf where nothing is hit
    image: NDArray[np.uint8]  # (H, W, 3) BGR
    cos_incidence: FloatArray  # (H, W) |cos| between the ray and the surface normal


def _pixel_rays(K: FloatArray, width: int, height: int) -> FloatArray:
    """``K^-1 [c, r, 1]`` for every pixel: (H, W, 3), z = 1."""
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    uv1 = np.stack([cols, rows, np.ones_like(cols)], axis=-1)
    out: FloatArray = uv1 @ np.linalg.inv(K).T
    return out


def _screen_rect(
    corners: FloatArray | None, T_world_cam: FloatArray, K: FloatArray, width: int, height: int
) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (r0, r1, c0, c1) that holds the projection of a bounding box, or None when
    it is off screen. Conservative: the whole image when a corner is behind the camera."""
    if corners is None:
        return 0, height, 0, width
    Xc = (corners - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    if Xc[:, 2].max() <= 1e-6:
        return None
    if Xc[:, 2].min() < 1e-3:
        return 0, height, 0, width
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
    prims: list[_Primitive], T_world_cam: FloatArray, K: FloatArray, rays_cam: FloatArray
) -> _View:
    """Ray-cast every pixel against every primitive and shade the nearest hit."""
    height, width = rays_cam.shape[:2]
    R = T_world_cam[:3, :3]
    o = T_world_cam[:3, 3].copy()
    d_world = rays_cam @ R.T  # (H, W, 3); camera z of o + t d is t
    t_best = np.full((height, width), np.inf)
    idx = np.full((height, width), -1, dtype=np.int64)
    for k, prim in enumerate(prims):
        rect = _screen_rect(prim.corners(), T_world_cam, K, width, height)
        if rect is None:
            continue
        r0, r1, c0, c1 = rect
        t = prim.intersect(o, d_world[r0:r1, c0:c1].reshape(-1, 3)).reshape(r1 - r0, c1 - c0)
        tb = t_best[r0:r1, c0:c1]
        closer = t < tb
        tb[closer] = t[closer]
        idx[r0:r1, c0:c1][closer] = k
    color = np.zeros((height, width, 3))
    cos_inc = np.zeros((height, width))
    for k in np.unique(idx):
        if k < 0:
            continue
        prim = prims[int(k)]
        sel = idx == k
        d = d_world[sel]
        X = o + t_best[sel][:, None] * d
        normal, tc, face = prim.surface(X)
        value = _value_noise(tc, prim.key)
        shade = 0.5 + 0.5 * np.clip(normal @ _LIGHT, 0.0, 1.0)
        color[sel] = prim.colors[face] * ((0.22 + 0.78 * value) * shade)[:, None]
        cos_inc[sel] = np.abs(np.einsum("ij,ij->i", normal, d)) / np.linalg.norm(d, axis=1)
    img = np.clip(np.round(color * 255.0), 0, 255).astype(np.uint8)
    # a slight lens blur, as real optics give (also tames aliasing of the finest texture cells)
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    return _View(depth=t_best, image=img, cos_incidence=cos_inc)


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


def _inward_layout(n: int, rng: np.random.Generator) -> _Layout:
    centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])
    half = np.array([rng.uniform(3.2, 3.8), rng.uniform(3.2, 3.8)])
    height = float(rng.uniform(2.6, 3.0))
    radius = float(rng.uniform(2.0, 2.5))
    span = _deg(rng, 120.0, 180.0)
    a0 = float(rng.uniform(0.0, 2.0 * math.pi))
    target_z = float(rng.uniform(0.3, 0.5))
    poses = []
    for k in range(n):
        az = a0 + span * (k / (n - 1) - 0.5) + _deg(rng, -3.0, 3.0)
        r = radius + float(rng.uniform(-0.1, 0.1))
        eye = np.array([centre[0] + r * math.cos(az), centre[1] + r * math.sin(az), rng.uniform(1.2, 1.6)])
        target = np.array([centre[0], centre[1], target_z]) + rng.normal(0.0, 0.06, size=3)
        poses.append(_pose(_look_rotation(target - eye, _deg(rng, -2.0, 2.0)), eye))
    # a cluster of objects within ~0.9 m of the centre, on a jittered hexagonal pattern
    slots: list[tuple[float, float, float, float]] = [(float(centre[0]), float(centre[1]), 0.28, 0.9)]
    rot = float(rng.uniform(0.0, 2.0 * math.pi))
    for j in range(6):
        a = rot + j * math.pi / 3.0
        slots.append((centre[0] + 0.68 * math.cos(a), centre[1] + 0.68 * math.sin(a), 0.22, 0.9))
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
    for y, xs in ((1.3, (-0.45, 0.45)), (2.1, (-0.9, 0.0, 0.9)), (3.0, (-1.3, -0.2, 0.9)), (3.8, (-0.7, 0.6))):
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
    """One frame's objects: each slot gets a box, a sphere or a cylinder (or stays empty)."""
    prims: list[_Primitive] = []
    for n, (x, y, size, max_h) in enumerate(layout.slots):
        if rng.uniform() < 0.12:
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
    if not opts.max_range_m > 0 or not opts.depth_scale > 0:
        raise ValueError("max_range_m and depth_scale: expected positive numbers")
    if opts.prior_rot_deg < 0 or opts.prior_trans_m < 0:
        raise ValueError("prior_rot_deg and prior_trans_m: expected non-negative numbers")


def make_rig(opts: SyntheticOptions) -> Scene:
    """Generate a synthetic rig: cameras ``c0..c{n-1}`` (``c0`` is the reference), ``n_frames``
    synchronized RGB-D captures, ground-truth ``T_ref_cam`` and priors perturbed from it by
    exactly ``prior_rot_deg`` / ``prior_trans_m``. Depth is float metres (``write_scene``
    quantizes it to ``depth_scale`` when saving)."""
    _check(opts)
    rng_rig, rng_prior, rng_noise = np.random.default_rng(opts.seed).spawn(3)
    n = opts.n_cameras
    layouts = {"inward": _inward_layout, "bar": _bar_layout, "outward": _outward_layout}
    layout = layouts[opts.kind](n, rng_rig)
    room_colors = np.stack([_random_color(rng_rig) for _ in range(6)])
    room = _Room(layout.room_lo, layout.room_hi, key=1, colors=room_colors)

    K = np.array(
        [[opts.fx, 0.0, (opts.width - 1) / 2.0], [0.0, opts.fx, (opts.height - 1) / 2.0], [0.0, 0.0, 1.0]]
    )
    ids = [f"c{k}" for k in range(n)]
    cameras = [Camera(id=cid, width=opts.width, height=opts.height, K=K.copy()) for cid in ids]
    T_world_ref = layout.T_world_cams[0]
    T_ref_world = invert(T_world_ref)
    ground_truth = {cid: T_ref_world @ T for cid, T in zip(ids, layout.T_world_cams, strict=True)}
    ground_truth[ids[0]] = np.eye(4)
    priors = {ids[0]: np.eye(4)}
    for cid in ids[1:]:
        priors[cid] = perturb(ground_truth[cid], opts.prior_rot_deg, opts.prior_trans_m, rng_prior)

    rays_cam = _pixel_rays(K, opts.width, opts.height)
    frames: list[Frame] = []
    for f in range(opts.n_frames):
        prims: list[_Primitive] = [room, *_objects(layout, rng_rig, key0=100 * (f + 1))]
        images: dict[str, NDArray[np.uint8]] = {}
        depths: dict[str, FloatArray] = {}
        for cid, T_world_cam in zip(ids, layout.T_world_cams, strict=True):
            view = _render(prims, T_world_cam, K, rays_cam)
            z = view.depth
            valid = np.isfinite(z) & (z > 0) & (z <= opts.max_range_m)
            z = np.where(valid, z, 0.0)
            # always draw the noise, so the stream does not depend on what was hit
            noise = rng_noise.standard_normal(z.shape)
            if opts.depth_noise:
                z = np.where(valid, z + noise * depth_noise_sigma(z), 0.0)
                z[(view.cos_incidence < _GRAZING_COS) | (z <= 0)] = 0.0
            images[cid] = view.image
            depths[cid] = z
        frames.append(Frame(t=float(f), images=images, depths=depths))

    noise = "with structured-light depth noise" if opts.depth_noise else "noise-free depth"
    return Scene(
        reference=ids[0],
        depth_scale=float(opts.depth_scale),
        cameras=cameras,
        frames=frames,
        priors=priors,
        ground_truth=ground_truth,
        extra={
            "description": (
                f"synthetic {layout.description}; {opts.n_frames} frame(s) at {opts.width}x{opts.height}, "
                f"fx={opts.fx:g}, {noise}, seed {opts.seed}"
            )
        },
    )
