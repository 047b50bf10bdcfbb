"""``vggt``: initial poses from VGGT (facebookresearch/vggt), loaded from a local checkpoint.

VGGT is not on PyPI and its weights come from a hub this project cannot reach, so both the package
and ``torch`` are imported lazily, on the first :meth:`VggtPrior.load` / :meth:`VggtPrior.estimate`,
and their absence is a :class:`PriorError` that names the install step.

Facts used here (from VGGT's code):

* ``VGGT(img_size=518, patch_size=14, embed_dim=1024, enable_camera=True, enable_point=True,
  enable_depth=True, enable_track=True)``; ``model(images)`` with ``images`` a float (S, 3, H, W)
  tensor in [0, 1] RGB returns a dict with ``"pose_enc"`` (B, S, 9) and, with the depth head,
  ``"depth"`` (B, S, H, W, 1) and ``"depth_conf"``.
* ``pose_enc = [t (3), quaternion (x, y, z, w) (4), fov_h, fov_w]``; ``[R(q) | t]`` is
  camera-from-world (OpenCV axes) with the world = the FIRST input image's camera, at a scale
  normalized per call (not metric). Depth shares that scale.
* Intrinsics from the FoV: ``fy = (H/2) / tan(fov_h/2)``, ``fx = (W/2) / tan(fov_w/2)``, principal
  point at ``(W/2, H/2)``, in pixels of the preprocessed image.
* Preprocessing, "crop" (default): width to 518, height ``round(H * 518 / W / 14) * 14`` (bicubic),
  rows centre-cropped to 518 when taller; "pad": largest side to 518, the other rounded to a
  multiple of 14, padded to 518x518 with white (1.0), centred. Images of different shapes in one
  call are padded (white, centred) to the largest.
* A pruned load keeps the state-dict keys under ``aggregator.`` and ``camera_head.`` (and
  ``depth_head.`` where depth is needed): point and track heads are dropped (about 1,125M of
  1,257M parameters kept).

Pixel conventions: ours (pixel centres at integer coordinates). A resize by ``s`` maps ``u`` to
``(u + 0.5) s - 0.5`` (as ``cv2.resize`` does), then a crop subtracts / a pad adds its offset.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import invert
from gmac_graph.priors.align import rescale
from gmac_graph.priors.base import PriorError, PriorEstimate
from gmac_graph.rig import RigBatch

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]

log = logging.getLogger("gmac.priors.vggt")

VGGT_INSTALL = "the 'vggt' package is not installed: pip install git+https://github.com/facebookresearch/vggt"
TORCH_INSTALL = "the 'torch' package is not installed: pip install -e '.[network]'"
SAFETENSORS_INSTALL = "the 'safetensors' package is not installed: pip install safetensors"

TARGET_SIZE = 518
PATCH_SIZE = 14
KEEP_PREFIXES = ("aggregator.", "camera_head.")
DEPTH_PREFIX = "depth_head."


# --------------------------------------------------------------------------------------------
# pose encoding


def quat_to_rotation(q_xyzw: FloatArray) -> FloatArray:
    """Unit quaternion ``(x, y, z, w)`` (scalar last; normalized here) -> 3x3 rotation matrix."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not n > 1e-12 or not np.isfinite(n):
        raise ValueError(f"quaternion: expected a non-zero finite (x, y, z, w), got {q.tolist()}")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quat(R: FloatArray) -> FloatArray:
    """3x3 rotation matrix -> unit quaternion ``(x, y, z, w)`` with ``w >= 0`` (the inverse of
    :func:`quat_to_rotation`; the best-conditioned of the four branches)."""
    M = np.asarray(R, dtype=np.float64)
    m00, m01, m02 = M[0]
    m10, m11, m12 = M[1]
    m20, m21, m22 = M[2]
    tr = m00 + m11 + m22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = np.array([(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, s / 4.0])
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        q = np.array([s / 4.0, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s])
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        q = np.array([(m01 + m10) / s, s / 4.0, (m12 + m21) / s, (m02 - m20) / s])
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        q = np.array([(m02 + m20) / s, (m12 + m21) / s, s / 4.0, (m10 - m01) / s])
    q = q / np.linalg.norm(q)
    out: FloatArray = -q if q[3] < 0 else q
    return out


def decode_pose_encoding(enc: FloatArray) -> tuple[list[FloatArray], FloatArray, FloatArray]:
    """VGGT's ``pose_enc`` (S, 9) -> (``T_cam_world`` per image as 4x4, ``fov_h`` (S,), ``fov_w`` (S,))
    in radians. ``[R(q) | t]`` maps world points into the camera; ``q`` is (x, y, z, w), normalized."""
    E = np.asarray(enc, dtype=np.float64)
    if E.ndim == 1:
        E = E[None]
    if E.ndim != 2 or E.shape[1] != 9:
        raise ValueError(f"pose_enc: expected shape (S, 9), got {np.shape(enc)}")
    poses = []
    for row in E:
        T = np.eye(4)
        T[:3, :3] = quat_to_rotation(row[3:7])
        T[:3, 3] = row[:3]
        poses.append(T)
    return poses, E[:, 7].copy(), E[:, 8].copy()


def encode_pose(T_cam_world: FloatArray, fov_h: float, fov_w: float) -> FloatArray:
    """The inverse of :func:`decode_pose_encoding` for one image: ``[t, q (x, y, z, w), fov_h, fov_w]``."""
    T = np.asarray(T_cam_world, dtype=np.float64)
    out = np.empty(9)
    out[:3] = T[:3, 3]
    out[3:7] = rotation_to_quat(T[:3, :3])
    out[7] = fov_h
    out[8] = fov_w
    return out


def poses_from_encoding(enc: FloatArray, reference_index_in_input: int) -> list[FloatArray]:
    """``T_ref_cam`` (camera-to-reference) per input image, in input order:
    ``T_ref_world @ inv(T_cam_world)`` with ``T_ref_world`` the reference image's ``T_cam_world``."""
    T_cam_world, _, _ = decode_pose_encoding(enc)
    if not 0 <= reference_index_in_input < len(T_cam_world):
        raise ValueError(
            f"reference_index_in_input: {reference_index_in_input} out of 0..{len(T_cam_world) - 1}"
        )
    T_ref_world = T_cam_world[reference_index_in_input]
    out = []
    for T in T_cam_world:
        P = T_ref_world @ invert(T)
        out.append(P)
    out[reference_index_in_input] = np.eye(4)
    return out


def intrinsics_from_fov(fov_h: float, fov_w: float, width: int, height: int) -> FloatArray:
    """VGGT's pinhole K of a ``width`` x ``height`` network image: focal lengths from the FoV,
    principal point at ``(W/2, H/2)`` (as VGGT's own ``pose_encoding_to_extri_intri``)."""
    K = np.eye(3)
    K[0, 0] = (width / 2.0) / math.tan(fov_w / 2.0)
    K[1, 1] = (height / 2.0) / math.tan(fov_h / 2.0)
    K[0, 2] = width / 2.0
    K[1, 2] = height / 2.0
    return K


# --------------------------------------------------------------------------------------------
# checkpoints


def _numel(v: Any) -> int:
    numel = getattr(v, "numel", None)
    if callable(numel):
        return int(numel())
    return int(np.size(v))


def strip_module_prefix(key: str) -> str:
    """``module.`` prefixes (DataParallel / DDP wrappers) removed, however many."""
    while key.startswith("module."):
        key = key[len("module.") :]
    return key


def unwrap_checkpoint(obj: Any, source: str = "checkpoint") -> Mapping[str, Any]:
    """The state dict inside a loaded checkpoint: the object itself, or its ``"model"`` /
    ``"state_dict"`` entry (a training checkpoint)."""
    if isinstance(obj, Mapping):
        for key in ("model", "state_dict"):
            inner = obj.get(key)
            if isinstance(inner, Mapping):
                return inner
        return obj
    raise PriorError(
        f"{source}: expected a state dict (a mapping of names to tensors), got {type(obj).__name__}"
    )


def prune_state_dict(
    sd: Mapping[str, Any], keep_depth: bool, source: str = "checkpoint"
) -> tuple[dict[str, Any], int, int]:
    """The part of a VGGT state dict that the camera prior needs: keys under ``aggregator.`` and
    ``camera_head.`` (and ``depth_head.`` with ``keep_depth``), ``module.`` prefixes stripped.
    Returns ``(pruned, kept parameters, total parameters)``; counts by ``.numel()`` or ``np.size``.
    Raises :class:`PriorError` naming ``source`` when it is not a VGGT checkpoint."""
    prefixes = (*KEEP_PREFIXES, DEPTH_PREFIX) if keep_depth else KEEP_PREFIXES
    pruned: dict[str, Any] = {}
    kept = total = 0
    for raw_key, value in sd.items():
        key = strip_module_prefix(str(raw_key))
        n = _numel(value)
        total += n
        if key.startswith(prefixes):
            pruned[key] = value
            kept += n
    for prefix in KEEP_PREFIXES:
        if not any(k.startswith(prefix) for k in pruned):
            sample = ", ".join(list(map(str, sd.keys()))[:3]) or "none"
            raise PriorError(f"{source}: not a VGGT checkpoint (no '{prefix}' keys; first keys: {sample})")
    if keep_depth and not any(k.startswith(DEPTH_PREFIX) for k in pruned):
        raise PriorError(
            f"{source}: has no '{DEPTH_PREFIX}' weights, needed for a camera without sensor depth"
        )
    return pruned, kept, total


def load_checkpoint(path: Path) -> Mapping[str, Any]:
    """A checkpoint's state dict: ``.safetensors`` through ``safetensors.torch.load_file``, anything
    else (``.pt`` / ``.pth`` / ``.bin``) through ``torch.load(weights_only=True)``, unwrapped."""
    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError as exc:
            raise PriorError(SAFETENSORS_INSTALL) from exc
        try:
            return dict(load_file(str(path), device="cpu"))
        except Exception as exc:  # a corrupt file: name it
            raise PriorError(f"--backbone-checkpoint: {path}: could not read as safetensors ({exc})") from exc
    torch = import_torch()
    try:
        try:
            obj = torch.load(str(path), map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError:  # not a zip checkpoint: mmap is not possible
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise PriorError(f"--backbone-checkpoint: {path}: could not load ({exc})") from exc
    return unwrap_checkpoint(obj, f"--backbone-checkpoint: {path}")


# --------------------------------------------------------------------------------------------
# preprocessing geometry


class NetworkGeometry(NamedTuple):
    """How a camera image maps into the network's image: ``width`` x ``height`` pixels, our ``K``
    in those pixels, the ``offset`` (dx, dy) added after the resize (negative: crop, positive:
    pad) and the resize ``scale`` (sx, sy) = resized size / original size per axis."""

    width: int
    height: int
    K: FloatArray
    offset: tuple[int, int]
    scale: tuple[float, float]


def map_intrinsics(K: FloatArray, scale: tuple[float, float], offset: tuple[float, float]) -> FloatArray:
    """``K`` of an image resized by ``scale`` then shifted by ``offset`` (pixel centres at integers)."""
    sx, sy = scale
    dx, dy = offset
    out = np.array(K, dtype=np.float64)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5 + dx
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5 + dy
    return out


def unmap_intrinsics(K_net: FloatArray, geom: NetworkGeometry) -> FloatArray:
    """The inverse of :func:`map_intrinsics`: a K in network pixels back in the camera's pixels."""
    sx, sy = geom.scale
    dx, dy = geom.offset
    out = np.array(K_net, dtype=np.float64)
    out[0, 0] /= sx
    out[0, 1] /= sx
    out[1, 1] /= sy
    out[0, 2] = (out[0, 2] - dx + 0.5) / sx - 0.5
    out[1, 2] = (out[1, 2] - dy + 0.5) / sy - 0.5
    return out


def to_network_pixels(geom: NetworkGeometry, uv: FloatArray) -> FloatArray:
    """Camera pixels (N, 2) -> network pixels."""
    p = np.asarray(uv, dtype=np.float64)
    s = np.array(geom.scale)
    return (p + 0.5) * s - 0.5 + np.array(geom.offset, dtype=np.float64)


def from_network_pixels(geom: NetworkGeometry, uv_net: FloatArray) -> FloatArray:
    """Network pixels (N, 2) -> camera pixels."""
    p = np.asarray(uv_net, dtype=np.float64)
    s = np.array(geom.scale)
    return (p - np.array(geom.offset, dtype=np.float64) + 0.5) / s - 0.5


def _resized_size(width: int, height: int, mode: str, target: int) -> tuple[int, int]:
    if mode == "crop":
        return target, round(height * (target / width) / PATCH_SIZE) * PATCH_SIZE
    if mode == "pad":
        if width >= height:
            return target, round(height * (target / width) / PATCH_SIZE) * PATCH_SIZE
        return round(width * (target / height) / PATCH_SIZE) * PATCH_SIZE, target
    raise ValueError(f"mode: expected 'crop' or 'pad', got {mode!r}")


def preprocess_geometry(
    width: int, height: int, K: FloatArray, mode: str = "crop", target: int = TARGET_SIZE
) -> NetworkGeometry:
    """Where a ``width`` x ``height`` image and its ``K`` land in VGGT's input (see the module
    docstring for the two modes). The x and y scales differ slightly by the rounding to 14."""
    if width <= 0 or height <= 0:
        raise ValueError(f"image size: expected positive width and height, got {width}x{height}")
    rw, rh = _resized_size(width, height, mode, target)
    scale = (rw / width, rh / height)
    if mode == "crop":
        if rh > target:
            offset = (0, -((rh - target) // 2))
            new_w, new_h = rw, target
        else:
            offset = (0, 0)
            new_w, new_h = rw, rh
    else:
        offset = ((target - rw) // 2, (target - rh) // 2)
        new_w, new_h = target, target
    return NetworkGeometry(new_w, new_h, map_intrinsics(K, scale, offset), offset, scale)


def pad_geometry(geom: NetworkGeometry, width: int, height: int) -> NetworkGeometry:
    """``geom`` placed centred on a larger ``width`` x ``height`` canvas (as VGGT's loader pads
    images of different shapes to the largest)."""
    px, py = (width - geom.width) // 2, (height - geom.height) // 2
    if px < 0 or py < 0:
        raise ValueError(f"canvas {width}x{height} smaller than the image {geom.width}x{geom.height}")
    offset = (geom.offset[0] + px, geom.offset[1] + py)
    K = geom.K.copy()
    K[0, 2] += px
    K[1, 2] += py
    return NetworkGeometry(width, height, K, offset, geom.scale)


def _place(img: NDArray[Any], geom: NetworkGeometry, rw: int, rh: int, fill: float) -> NDArray[Any]:
    """A resized (rh, rw, ...) image placed on the network canvas at ``geom.offset`` (crop or pad)."""
    out = np.full((geom.height, geom.width, *img.shape[2:]), fill, dtype=img.dtype)
    dx, dy = geom.offset
    # canvas rows/cols [y0, y1) take resized rows/cols [y0 - dy, y1 - dy)
    x0, y0 = max(dx, 0), max(dy, 0)
    x1, y1 = min(dx + rw, geom.width), min(dy + rh, geom.height)
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = img[y0 - dy : y1 - dy, x0 - dx : x1 - dx]
    return out


def preprocess_image(
    bgr: NDArray[np.uint8],
    mode: str = "crop",
    target: int = TARGET_SIZE,
    geom: NetworkGeometry | None = None,
) -> Float32Array:
    """A BGR uint8 image as VGGT's input: float32 (3, H', W') RGB in [0, 1], resized with
    ``cv2.INTER_CUBIC`` and cropped / padded (white) as :func:`preprocess_geometry` says (or as
    ``geom``, e.g. one padded to a common canvas by :func:`pad_geometry`)."""
    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise ValueError(f"image: expected an (H, W, 3) BGR image, got shape {bgr.shape}")
    h, w = bgr.shape[:2]
    if geom is None:
        geom = preprocess_geometry(w, h, np.eye(3), mode, target)
    rw, rh = round(geom.scale[0] * w), round(geom.scale[1] * h)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    resized = cv2.resize(rgb, (rw, rh), interpolation=cv2.INTER_CUBIC)
    placed = _place(resized.astype(np.float32) / 255.0, geom, rw, rh, 1.0)
    out: Float32Array = np.ascontiguousarray(placed.transpose(2, 0, 1))
    return out


def warp_to_network(
    image: NDArray[Any], geom: NetworkGeometry, interpolation: int = cv2.INTER_NEAREST
) -> NDArray[Any]:
    """A per-pixel map of the camera (e.g. metric depth, 0 invalid) resampled into the network
    image by the exact pixel mapping (nearest by default, so depth values are not blended);
    network pixels outside the camera image are 0."""
    u, v = np.meshgrid(np.arange(geom.width, dtype=np.float64), np.arange(geom.height, dtype=np.float64))
    src = from_network_pixels(geom, np.stack([u.ravel(), v.ravel()], axis=1))
    map_x = src[:, 0].reshape(u.shape).astype(np.float32)
    map_y = src[:, 1].reshape(u.shape).astype(np.float32)
    return cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def resample_to_camera(map_net: NDArray[Any], geom: NetworkGeometry, width: int, height: int) -> FloatArray:
    """A per-pixel network output (H', W') (e.g. predicted depth) back at the camera's
    ``width`` x ``height`` pixels (bilinear); camera pixels that the network did not see (a crop)
    are 0."""
    m = np.asarray(map_net, dtype=np.float32)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    dst = to_network_pixels(geom, np.stack([u.ravel(), v.ravel()], axis=1))
    map_x = dst[:, 0].reshape(u.shape).astype(np.float32)
    map_y = dst[:, 1].reshape(u.shape).astype(np.float32)
    out = cv2.remap(m, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    seen = (map_x >= -0.5) & (map_x <= m.shape[1] - 0.5) & (map_y >= -0.5) & (map_y <= m.shape[0] - 0.5)
    out[~seen] = 0.0
    out[~np.isfinite(out)] = 0.0
    res: FloatArray = out
    return res


def depth_scale(sensor: Sequence[FloatArray], predicted: Sequence[FloatArray]) -> tuple[float, int]:
    """``median(sensor / predicted)`` over the pixels valid (positive, finite) in both, pooled over
    the pairs of maps; ``(nan, 0)`` without any. Returns ``(scale, pixels used)``."""
    ratios = []
    for s, p in zip(sensor, predicted, strict=True):
        s = np.asarray(s, dtype=np.float64)
        p = np.asarray(p, dtype=np.float64)
        ok = np.isfinite(s) & np.isfinite(p) & (s > 0) & (p > 1e-9)
        ratios.append(s[ok] / p[ok])
    r = np.concatenate(ratios) if ratios else np.empty(0)
    if r.size == 0:
        return float("nan"), 0
    return float(np.median(r)), int(r.size)


# --------------------------------------------------------------------------------------------
# lazy imports


def import_torch(device: str | None = None) -> Any:
    """``torch``, or a :class:`PriorError` naming the install step; with ``device`` 'cuda', also
    checks that CUDA is there."""
    try:
        import torch
    except ImportError as exc:
        raise PriorError(TORCH_INSTALL) from exc
    if device is not None and device.startswith("cuda") and not torch.cuda.is_available():
        raise PriorError(f"--device: {device!r} requested but torch sees no CUDA device (use --device cpu)")
    return torch


def _import_vggt_class() -> Any:
    try:
        from vggt.models.vggt import VGGT
    except ImportError as exc:
        raise PriorError(VGGT_INSTALL) from exc
    return VGGT


def _first_images(batch: RigBatch, prior: str) -> list[NDArray[np.uint8]]:
    out = []
    for cid, imgs in zip(batch.camera_ids, batch.images, strict=True):
        if not imgs:
            raise PriorError(f"images: camera {cid} has no image (--prior {prior} needs one per camera)")
        out.append(imgs[0])
    return out


def _sensor_depth(batch: RigBatch, c: int) -> FloatArray | None:
    stack = batch.depths[c]
    return None if stack is None else np.asarray(stack.raw[0], dtype=np.float64)


# --------------------------------------------------------------------------------------------
# the provider


class VggtPrior:
    """Initial poses from VGGT run on frame 0 of every camera, the reference's image first.

    The translation scale is VGGT's own (normalized per call): with the depth head run (some
    camera lacks sensor depth) and sensor depth on at least one camera, the scale is set from
    ``median(sensor / predicted depth)`` and the estimate is metric; otherwise it stays
    non-metric and :func:`gmac_graph.priors.to_metric` aligns it to the sensor depth."""

    name = "vggt"
    sigma_rot_deg = 2.0
    sigma_trans = 0.1  # in VGGT's normalized units (rescaled with the translations)

    def __init__(self, checkpoint: Path, device: str = "cpu", mode: str = "crop") -> None:
        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise PriorError(f"--backbone-checkpoint: {checkpoint}: no such file")
        if device != "cpu" and not device.startswith("cuda"):
            raise PriorError(f"--device: expected 'cpu' or 'cuda', got {device!r}")
        if mode not in ("crop", "pad"):
            raise PriorError(f"mode: expected 'crop' or 'pad', got {mode!r}")
        self.checkpoint = checkpoint
        self.device = device
        self.mode = mode
        self._model: Any = None
        self._model_depth: bool | None = None
        self.load_stats: dict[str, Any] = {}

    def load(self, keep_depth: bool = False) -> Any:
        """Build VGGT without its point and track heads (and without the depth head unless
        ``keep_depth``), load the pruned checkpoint (strict) and move it to the device. Cached (a
        model loaded with the depth head serves both)."""
        if self._model is not None and (self._model_depth or not keep_depth):
            return self._model
        torch = import_torch(self.device)
        VGGT = _import_vggt_class()
        t0 = time.perf_counter()
        sd = load_checkpoint(self.checkpoint)
        pruned, kept, total = prune_state_dict(sd, keep_depth, f"--backbone-checkpoint: {self.checkpoint}")
        del sd
        model = VGGT(enable_camera=True, enable_point=False, enable_depth=keep_depth, enable_track=False)
        try:
            model.load_state_dict(pruned, strict=True)
        except RuntimeError as exc:
            raise PriorError(f"--backbone-checkpoint: {self.checkpoint}: does not fit VGGT ({exc})") from exc
        model = model.eval().to(torch.device(self.device))
        seconds = time.perf_counter() - t0
        log.info(
            "VGGT: kept %d of %d parameters (%.1f%%) from %s in %.1f s",
            kept,
            total,
            100.0 * kept / max(total, 1),
            self.checkpoint,
            seconds,
        )
        self._model, self._model_depth = model, keep_depth
        self.load_stats = {"params_kept": kept, "params_total": total, "load_s": seconds}
        return model

    def _forward(self, model: Any, images: Float32Array) -> tuple[FloatArray, FloatArray | None]:
        """Run VGGT on (S, 3, H, W) images in [0, 1]: ``(pose_enc (S, 9), depth (S, H, W) or None)``.
        The only place that touches torch tensors."""
        torch = import_torch(self.device)
        x = torch.from_numpy(np.ascontiguousarray(images)).to(torch.device(self.device))
        with torch.no_grad():
            if self.device.startswith("cuda"):
                dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
                with torch.autocast("cuda", dtype=dtype):
                    pred = model(x)
            else:
                pred = model(x)
        enc = pred["pose_enc"].float().cpu().numpy().reshape(-1, 9).astype(np.float64)
        depth = None
        if "depth" in pred and pred["depth"] is not None:
            d = pred["depth"].float().cpu().numpy()
            depth = d.reshape(-1, d.shape[-3], d.shape[-2]).astype(np.float64)
        return enc, depth

    def estimate(self, batch: RigBatch) -> PriorEstimate:
        t_start = time.perf_counter()
        images = _first_images(batch, self.name)
        n = len(batch.camera_ids)
        order = [batch.reference] + [c for c in range(n) if c != batch.reference]
        keep_depth = any(d is None for d in batch.depths)
        geoms = network_geometries(batch, images, self.mode)
        stacked = np.stack([preprocess_image(images[c], geom=geoms[c]) for c in order])
        model = self.load(keep_depth)
        t0 = time.perf_counter()
        enc, depth = self._forward(model, stacked)
        forward_s = time.perf_counter() - t0
        est = estimate_from_outputs(
            batch, order, geoms, enc, depth if keep_depth else None, self.sigma_rot_deg, self.sigma_trans
        )
        est.stats.update(self.load_stats)
        est.stats.update(
            prior=self.name,
            forward_s=forward_s,
            seconds=time.perf_counter() - t_start,
            mode=self.mode,
            device=self.device,
        )
        return est


def network_geometries(
    batch: RigBatch, images: Sequence[NDArray[np.uint8]], mode: str = "crop"
) -> list[NetworkGeometry]:
    """Per camera (camera order) its geometry in the common network canvas (the largest
    preprocessed shape; smaller ones padded, centred)."""
    base = [preprocess_geometry(im.shape[1], im.shape[0], batch.K[c], mode) for c, im in enumerate(images)]
    W = max(g.width for g in base)
    H = max(g.height for g in base)
    return [pad_geometry(g, W, H) for g in base]


def estimate_from_outputs(
    batch: RigBatch,
    order: list[int],
    geoms: list[NetworkGeometry],
    enc: FloatArray,
    depth: FloatArray | None,
    sigma_rot_deg: float = VggtPrior.sigma_rot_deg,
    sigma_trans: float = VggtPrior.sigma_trans,
) -> PriorEstimate:
    """A :class:`PriorEstimate` from VGGT's outputs on the images in ``order`` (input index ->
    camera): ``enc`` (S, 9) and optionally ``depth`` (S, H', W') in network pixels. Pure numpy."""
    n = len(batch.camera_ids)
    if len(order) != n or sorted(order) != list(range(n)) or order[0] != batch.reference:
        raise ValueError(
            f"order: expected a permutation of the cameras with the reference first, got {order}"
        )
    T_in = poses_from_encoding(enc, 0)
    T_ref_cam: list[FloatArray] = [np.eye(4) for _ in range(n)]
    for i, c in enumerate(order):
        T_ref_cam[c] = T_in[i]
    _, fov_h, fov_w = decode_pose_encoding(enc)
    intrinsics: dict[str, list[list[float]]] = {}
    for i, c in enumerate(order):
        g = geoms[c]
        K_net = intrinsics_from_fov(float(fov_h[i]), float(fov_w[i]), g.width, g.height)
        intrinsics[batch.camera_ids[c]] = unmap_intrinsics(K_net, g).tolist()
    depth_cam: list[FloatArray | None] | None = None
    if depth is not None:
        depth_cam = [None] * n
        for i, c in enumerate(order):
            imgs = batch.images[c]
            assert imgs is not None
            h, w = imgs[0].shape[:2]
            depth_cam[c] = resample_to_camera(depth[i], geoms[c], w, h)
    sig_t = [0.0 if c == batch.reference else sigma_trans for c in range(n)]
    stats: dict[str, Any] = {
        "network_intrinsics": intrinsics,
        "input_size": [geoms[0].width, geoms[0].height],
        "depth_head": depth is not None,
    }
    metric = False
    with_depth = [c for c in range(n) if batch.depths[c] is not None]
    if depth_cam is not None and with_depth:
        sensor: list[FloatArray] = []
        predicted: list[FloatArray] = []
        for c in with_depth:
            s_map, p_map = _sensor_depth(batch, c), depth_cam[c]
            if s_map is not None and p_map is not None and s_map.shape == p_map.shape:
                sensor.append(s_map)
                predicted.append(p_map)
        scale, used = depth_scale(sensor, predicted)
        stats["depth_scale_pixels"] = used
        if np.isfinite(scale) and scale > 0:
            T_ref_cam = rescale(T_ref_cam, scale, batch.reference)
            sig_t = [s * scale for s in sig_t]
            depth_cam = [None if d is None else d * scale for d in depth_cam]
            metric = True
            stats["metric_scale"] = scale
    return PriorEstimate(
        T_ref_cam=T_ref_cam,
        sigma_rot_deg=[0.0 if c == batch.reference else sigma_rot_deg for c in range(n)],
        sigma_trans_m=sig_t,
        metric=metric,
        depth=depth_cam,
        stats=stats,
    )
