"""Synthetic moving rigs: a rig of fixed extrinsics driven along a path through a static room.

Where :mod:`gmac_graph.synthetic.generator` films a still rig with the objects re-placed in every
frame, here the room and its furniture stay put and the rig moves: frame ``t`` is the capture at
step ``t`` of the rig's path, so camera j sees later what camera i saw before. The textures, the
ray casting, the depth noise and the sensor artefacts are the generator's.

Rig kinds (cameras on a ring of 0.1-0.2 m radius, 1.2-1.5 m above the floor, each camera
0-4 cm above or below the ring, pitched 8-14 deg down):

* ``"outward"``: ``n_cameras`` cameras facing outward at equal yaw steps (4 cameras: 90 deg apart;
  at a 60 deg field of view no two of them share any view at one instant);
* ``"mixed"``: cameras in pairs 45 deg apart, the pairs spread evenly around the ring (4 cameras:
  0, 45, 180, 225 deg): within a pair the fields overlap, between pairs they never do.

Paths (the body frame: x forward, y left, z up; each step turns, then moves forward):

* ``"arc"``: ``step_m`` forward per step and a yaw turn drawn uniformly in
  ``step_yaw_deg * [1 - yaw_jitter, 1 + yaw_jitter]`` (a turn of constant size would give every
  step the same relative motion, which leaves a hand-eye problem under-determined);
* ``"line"``: ``step_m`` forward per step, no turn (straight-line motion: a hand-eye degenerate case);
* ``"still"``: the rig stands still.

``wobble_deg`` adds a pitch and a roll drawn in +-``wobble_deg`` at every step (a cart on uneven
ground); 0 keeps the motion planar.

World frame: z up, floor at z = 0, the room centred on the origin. The rig frame is the reference
camera's (``c0``), so the ground-truth rig path is ``T_world_rig[t]`` = camera ``c0``'s pose at step
``t``, and camera c's pose at step t is ``T_world_rig[t] @ T_ref_cam[c]``.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np

from gmac_graph.geometry import FloatArray, invert, perturb
from gmac_graph.io.scene import Scene
from gmac_graph.synthetic.artefacts import check_artefacts, fixed_pattern
from gmac_graph.synthetic.generator import (
    SyntheticOptions,
    _check,
    _deg,
    _direction,
    _Layout,
    _look_rotation,
    _objects,
    _pixel_rays,
    _pose,
    _random_color,
    _render_frame,
    _RigSetup,
    _room_faces,
    _scene,
    _workers,
)

MotionKind = Literal["outward", "mixed"]
RigPath = Literal["arc", "line", "still"]

_MOTION_KINDS = ("outward", "mixed")
_PATHS = ("arc", "line", "still")
RIG_MOTION_KEY = "rig_motion"  # scene-level field: "moving" | "still"
RIG_PATH_KEY = "ground_truth_rig"  # scene-level field: T_world_rig per frame (evaluation only)


@dataclass(frozen=True)
class MotionOptions:
    """What :func:`make_moving_rig` generates (see the module docstring)."""

    kind: MotionKind = "outward"
    n_cameras: int = 4
    n_steps: int = 10
    path: RigPath = "arc"
    step_m: float = 0.2
    step_yaw_deg: float = 12.0
    yaw_jitter: float = 0.5  # "arc": each step's turn in step_yaw_deg * [1 - this, 1 + this]
    wobble_deg: float = 0.0  # pitch and roll per step, uniform in +-this
    fov_deg: float = 60.0
    width: int = 640
    height: int = 480
    depth_noise: bool = True
    prior_rot_deg: float = 1.1
    prior_trans_m: float = 0.05
    max_range_m: float = 6.0
    depth_scale: float = 1000.0
    artefacts: tuple[str, ...] = ()
    seed: int = 0


@dataclass
class MovingRig:
    """A moving rig's scene (one frame per step, ground-truth and prior extrinsics ``T_ref_cam``)
    and its ground-truth path ``T_world_rig`` (one 4x4 per step; the first is the identity)."""

    scene: Scene
    T_world_rig: list[FloatArray]
    T_body_cam: list[FloatArray]


def _check_motion(opts: MotionOptions) -> None:
    if opts.kind not in _MOTION_KINDS:
        raise ValueError(f"kind: expected one of {list(_MOTION_KINDS)}, got {opts.kind!r}")
    if opts.path not in _PATHS:
        raise ValueError(f"path: expected one of {list(_PATHS)}, got {opts.path!r}")
    if opts.n_steps < 1:
        raise ValueError(f"n_steps: expected at least 1, got {opts.n_steps}")
    if not 0.0 <= opts.step_m <= 1.0:
        raise ValueError(f"step_m: expected 0 to 1 m, got {opts.step_m}")
    if not 0.0 <= opts.step_yaw_deg <= 45.0:
        raise ValueError(f"step_yaw_deg: expected 0 to 45 deg, got {opts.step_yaw_deg}")
    if not 0.0 <= opts.yaw_jitter < 1.0:
        raise ValueError(f"yaw_jitter: expected 0 to 1, got {opts.yaw_jitter}")
    if not 0.0 <= opts.wobble_deg <= 10.0:
        raise ValueError(f"wobble_deg: expected 0 to 10 deg, got {opts.wobble_deg}")


def _base_options(opts: MotionOptions) -> SyntheticOptions:
    return SyntheticOptions(
        kind="outward",
        n_cameras=opts.n_cameras,
        n_frames=opts.n_steps,
        width=opts.width,
        height=opts.height,
        depth_noise=opts.depth_noise,
        prior_rot_deg=opts.prior_rot_deg,
        prior_trans_m=opts.prior_trans_m,
        max_range_m=opts.max_range_m,
        depth_scale=opts.depth_scale,
        seed=opts.seed,
        artefacts=opts.artefacts,
        fov_deg=opts.fov_deg,
    )


def _azimuths(opts: MotionOptions, rng: np.random.Generator) -> list[float]:
    """Each camera's yaw on the ring relative to the rig's heading (radians)."""
    n = opts.n_cameras
    if opts.kind == "outward":
        return [2.0 * math.pi * k / n + _deg(rng, -2.0, 2.0) for k in range(n)]
    groups = (n + 1) // 2
    out = []
    for k in range(n):
        g, m = divmod(k, 2)
        out.append(2.0 * math.pi * g / groups + math.radians(45.0) * m + _deg(rng, -2.0, 2.0))
    return out


def _rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _body_path(opts: MotionOptions, rng: np.random.Generator, rig_z: float) -> list[FloatArray]:
    """``T_world_body`` per step."""
    yaw_step = math.radians(opts.step_yaw_deg)
    if opts.path == "arc" and yaw_step > 0:
        # start on the circle the mean turn would drive, so the path stays about the room's centre
        radius = opts.step_m / (2.0 * math.sin(yaw_step / 2.0))
        pos, heading = np.array([min(radius, 1.2), 0.0]), math.pi / 2.0
    elif opts.path == "still":
        pos, heading = np.zeros(2), float(rng.uniform(0.0, 2.0 * math.pi))
    else:
        length = opts.step_m * max(opts.n_steps - 1, 0)
        pos, heading = np.array([-0.5 * length, 0.0]), 0.0
    out = []
    for t in range(opts.n_steps):
        if t > 0 and opts.path != "still":
            if opts.path == "arc":
                heading += yaw_step * float(rng.uniform(1.0 - opts.yaw_jitter, 1.0 + opts.yaw_jitter))
            pos = pos + opts.step_m * np.array([math.cos(heading), math.sin(heading)])
        w = math.radians(opts.wobble_deg)
        pitch = float(rng.uniform(-w, w)) if w > 0 else 0.0
        roll = float(rng.uniform(-w, w)) if w > 0 else 0.0
        R = _rot_z(heading) @ _rot_y(pitch) @ _rot_x(roll)
        out.append(_pose(R, np.array([pos[0], pos[1], rig_z])))
    return out


def _room_slots(
    lo: FloatArray, hi: FloatArray, rng: np.random.Generator, n_slots: int = 18
) -> list[tuple[float, float, float, float]]:
    """Furniture along the walls, all around the room, 0.5-1.0 m in front of them."""
    slots = []
    a0 = float(rng.uniform(0.0, 2.0 * math.pi))
    for k in range(n_slots):
        a = a0 + 2.0 * math.pi * k / n_slots + _deg(rng, -4.0, 4.0)
        u = np.array([math.cos(a), math.sin(a)])
        with np.errstate(divide="ignore"):
            wall = min(
                float(np.min(np.where(u > 0, hi / np.maximum(u, 1e-12), np.inf))),
                float(np.min(np.where(u < 0, lo / np.minimum(u, -1e-12), np.inf))),
            )
        p = (wall - float(rng.uniform(0.5, 1.0))) * u
        slots.append((float(p[0]), float(p[1]), 0.32, 1.5))
    return slots


def _moving_setup(
    opts: MotionOptions,
) -> tuple[_RigSetup, list[FloatArray], list[FloatArray], list[FloatArray]]:
    """The rig, ``T_world_rig`` per step (re-based on step 0), ``T_body_cam`` and ``T_world_body``."""
    _check_motion(opts)
    base = _base_options(opts)
    _check(base)
    rng_rig, rng_prior, rng_noise, rng_art = np.random.default_rng(opts.seed).spawn(4)
    n = opts.n_cameras
    half = np.array([rng_rig.uniform(3.0, 3.6), rng_rig.uniform(3.0, 3.6)])
    room_lo = np.array([-half[0], -half[1], 0.0])
    room_hi = np.array([half[0], half[1], float(rng_rig.uniform(2.6, 3.0))])
    ring = float(rng_rig.uniform(0.1, 0.2))
    rig_z = float(rng_rig.uniform(1.2, 1.5))
    T_body_cam = []
    for az in _azimuths(opts, rng_rig):
        forward = _direction(az, _deg(rng_rig, 8.0, 14.0))
        eye = np.array([ring * math.cos(az), ring * math.sin(az), float(rng_rig.uniform(-0.04, 0.04))])
        T_body_cam.append(_pose(_look_rotation(forward, _deg(rng_rig, -1.5, 1.5)), eye))
    T_world_body = _body_path(opts, rng_rig, rig_z)
    layout = _Layout(
        room_lo=room_lo,
        room_hi=room_hi,
        T_world_cams=[T_world_body[0] @ T for T in T_body_cam],
        slots=_room_slots(room_lo[:2], room_hi[:2], rng_rig),
        place_jitter=0.05,
        description=(
            f"moving {opts.kind} rig: {n} cameras on a ring of radius {ring:.2f} m, "
            f"{opts.fov_deg:g} deg field of view, {opts.n_steps} steps along a {opts.path} path "
            f"({opts.step_m:g} m"
            + (f", {opts.step_yaw_deg:g} deg yaw" if opts.path == "arc" else "")
            + (f", +-{opts.wobble_deg:g} deg wobble" if opts.wobble_deg > 0 else "")
            + " per step) through a static furnished room"
        ),
    )
    artefacts = check_artefacts(opts.artefacts)
    patterns = [
        fixed_pattern((opts.height, opts.width), 0.003, rng_art) if "correlated" in artefacts else None
        for _ in range(n)
    ]
    room = _room_faces(room_lo, room_hi, np.stack([_random_color(rng_rig) for _ in range(6)]))
    f = base.focal
    K = np.array([[f, 0.0, (opts.width - 1) / 2.0], [0.0, f, (opts.height - 1) / 2.0], [0.0, 0.0, 1.0]])
    ids = [f"c{k}" for k in range(n)]
    T_cam0_body = invert(T_body_cam[0])
    truth = {cid: T_cam0_body @ T for cid, T in zip(ids, T_body_cam, strict=True)}
    truth[ids[0]] = np.eye(4)
    priors = {ids[0]: np.eye(4)}
    for cid in ids[1:]:
        priors[cid] = perturb(truth[cid], opts.prior_rot_deg, opts.prior_trans_m, rng_prior)
    rays = _pixel_rays(K, opts.width, opts.height)
    rig = _RigSetup(
        opts=base,
        layout=layout,
        room=room,
        K=K,
        ids=ids,
        ground_truth=truth,
        priors=priors,
        rays_cam=rays,
        ray_inv_norm=1.0 / np.linalg.norm(rays, axis=0),
        rng_rig=rng_rig,
        rng_noise=rng_noise,
        rng_art=rng_art,
        artefacts=artefacts,
        patterns=patterns,
    )
    # the rig frame is c0's: T_world_rig[t] = T_world_body[t] @ T_body_cam0, re-based on step 0
    T_world_c0 = [T @ T_body_cam[0] for T in T_world_body]
    T_rig0 = invert(T_world_c0[0])
    return rig, [T_rig0 @ T for T in T_world_c0], T_body_cam, T_world_body


def make_moving_rig(opts: MotionOptions) -> MovingRig:
    """Generate a moving rig (see the module docstring): frame ``t`` is step ``t``; the scene says
    ``rig_motion: "moving"`` (``"still"`` on a still path) and carries the ground-truth path under
    ``ground_truth_rig`` (evaluation only). Depth is float metres."""
    rig, T_world_rig, T_body_cam, T_world_body = _moving_setup(opts)
    n = opts.n_cameras
    objects = _objects(rig.layout, rig.rng_rig, key0=100)
    with ThreadPoolExecutor(max_workers=_workers(n)) as pool:
        frames = [
            _render_frame(rig, t, [Tb @ Tc for Tc in T_body_cam], pool, float(t), objects)
            for t, Tb in enumerate(T_world_body)
        ]
    scene = _scene(rig, frames, dict(rig.ground_truth))
    scene.extra[RIG_MOTION_KEY] = "still" if opts.path == "still" else "moving"
    scene.extra[RIG_PATH_KEY] = [T.tolist() for T in T_world_rig]
    return MovingRig(scene=scene, T_world_rig=T_world_rig, T_body_cam=T_body_cam)
