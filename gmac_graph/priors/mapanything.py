"""``mapanything``: metric initial poses from MapAnything (facebookresearch/map-anything,
Apache-2.0), loaded from a local checkpoint.

MapAnything takes per-view images plus optional intrinsics and metric depth, and returns metric
camera-to-world poses (OpenCV axes). We give it, per camera, frame 0's image, our intrinsics and
the sensor depth where there is one, all resampled by us to one network resolution (so that its
own resize is the identity and the pixel mapping stays ours: :mod:`gmac_graph.priors.vggt`'s
:class:`NetworkGeometry`), and turn its poses into ``T_ref_cam = inv(T_world_ref) @ T_world_cam``.

Everything that touches MapAnything's API is in :func:`load_mapanything_model` and
:func:`run_mapanything`; the names they assume (from its README and code, not run here) are:

* ``from mapanything.models import MapAnything``; ``MapAnything.from_pretrained(local_dir)``
  (a Hugging Face ``PyTorchModelHubMixin``: ``config.json`` + ``model.safetensors`` in a folder),
  or ``MapAnything(**config)`` + ``load_state_dict`` for a single checkpoint file with a
  ``config.json`` beside it;
* ``from mapanything.utils.image import preprocess_inputs``: views
  ``{"img": (H, W, 3) uint8 RGB, "intrinsics": (3, 3), "depth_z": (H, W), "is_metric_scale":
  tensor([True])}`` -> normalized views, called with ``resize_mode="fixed_size", size=(W, H)``;
* ``model.infer(views, memory_efficient_inference=..., use_amp=..., amp_dtype="bf16",
  apply_mask=True, mask_edges=True)`` -> per view a dict with ``"camera_poses"`` (B, 4, 4)
  cam2world, ``"depth_z"`` (B, H, W, 1), ``"intrinsics"`` (B, 3, 3) and
  ``"metric_scaling_factor"`` (B,).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import invert
from gmac_graph.priors.base import PriorError, PriorEstimate
from gmac_graph.priors.vggt import (
    PATCH_SIZE,
    NetworkGeometry,
    import_torch,
    load_checkpoint,
    map_intrinsics,
    resample_to_camera,
    unmap_intrinsics,
    warp_to_network,
)
from gmac_graph.rig import RigBatch

FloatArray = NDArray[np.float64]

log = logging.getLogger("gmac.priors.mapanything")

MAPANYTHING_INSTALL = "the 'mapanything' package is not installed: pip install git+https://github.com/facebookresearch/map-anything"

# MapAnything's "fixed_mapping" resolutions for its 518 set: aspect ratio (W / H) -> (W, H)
RESOLUTIONS_518: dict[float, tuple[int, int]] = {
    1.000: (518, 518),
    1.321: (518, 392),
    1.542: (518, 336),
    1.762: (518, 294),
    2.056: (518, 252),
    3.083: (518, 168),
    0.757: (392, 518),
    0.649: (336, 518),
    0.567: (294, 518),
    0.486: (252, 518),
}


# --------------------------------------------------------------------------------------------
# pure pieces: views and poses


def target_size(sizes: list[tuple[int, int]]) -> tuple[int, int]:
    """The network resolution (W, H) for images of ``sizes`` (W, H): the 518-set entry closest
    to their mean aspect ratio, as MapAnything's own ``fixed_mapping`` picks it."""
    if not sizes:
        raise ValueError("sizes: expected at least one image size")
    aspect = float(np.mean([w / h for w, h in sizes]))
    key = min(RESOLUTIONS_518, key=lambda a: abs(a - aspect))
    return RESOLUTIONS_518[key]


def view_geometry(width: int, height: int, K: FloatArray, target_wh: tuple[int, int]) -> NetworkGeometry:
    """A ``width`` x ``height`` image scaled (one factor per axis after rounding) to cover
    ``target_wh`` and centre-cropped to it; our ``K`` mapped into those pixels."""
    tw, th = target_wh
    if width <= 0 or height <= 0 or tw % PATCH_SIZE or th % PATCH_SIZE:
        raise ValueError(f"view_geometry: bad sizes {width}x{height} -> {tw}x{th} (target a multiple of 14)")
    s = max(tw / width, th / height)
    rw, rh = max(tw, round(width * s)), max(th, round(height * s))
    scale = (rw / width, rh / height)
    offset = (-((rw - tw) // 2), -((rh - th) // 2))
    return NetworkGeometry(tw, th, map_intrinsics(K, scale, offset), offset, scale)


@dataclass
class ViewInput:
    """One camera's input to MapAnything, at the network resolution: RGB uint8 (H, W, 3), our K
    in those pixels, metric depth (H, W) (0 invalid) or None, and the geometry that maps it."""

    camera: int
    image_rgb: NDArray[np.uint8]
    K: FloatArray
    depth: NDArray[np.float32] | None
    geometry: NetworkGeometry


def resize_image(bgr: NDArray[np.uint8], geom: NetworkGeometry) -> NDArray[np.uint8]:
    """A BGR image as RGB uint8 at the network resolution (``cv2.INTER_AREA`` when shrinking,
    ``INTER_CUBIC`` otherwise), cropped as ``geom`` says."""
    h, w = bgr.shape[:2]
    rw, rh = round(geom.scale[0] * w), round(geom.scale[1] * h)
    interp = cv2.INTER_AREA if rw < w else cv2.INTER_CUBIC
    resized = cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (rw, rh), interpolation=interp)
    dx, dy = geom.offset
    out = resized[-dy : -dy + geom.height, -dx : -dx + geom.width]
    if out.shape[:2] != (geom.height, geom.width):
        raise ValueError(f"resize_image: got {out.shape[:2]}, expected {(geom.height, geom.width)}")
    return np.ascontiguousarray(out)


def build_views(batch: RigBatch, order: list[int]) -> list[ViewInput]:
    """MapAnything's inputs for frame 0 of the cameras in ``order`` (the reference first): every
    camera needs an image; depth goes in where the camera has it."""
    images = []
    for c in order:
        imgs = batch.images[c]
        if not imgs:
            raise PriorError(
                f"images: camera {batch.camera_ids[c]} has no image "
                "(--prior mapanything needs one per camera)"
            )
        images.append(imgs[0])
    target = target_size([(im.shape[1], im.shape[0]) for im in images])
    views = []
    for c, im in zip(order, images, strict=True):
        h, w = im.shape[:2]
        geom = view_geometry(w, h, batch.K[c], target)
        stack = batch.depths[c]
        depth = None
        if stack is not None and stack.raw.shape[1:] == (h, w):
            d = np.nan_to_num(np.asarray(stack.raw[0], dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            depth = warp_to_network(d, geom).astype(np.float32)
        views.append(ViewInput(c, resize_image(im, geom), geom.K.copy(), depth, geom))
    return views


def poses_from_cam2world(T_world_cam: list[FloatArray], reference_index: int) -> list[FloatArray]:
    """Camera-to-world poses -> ``T_ref_cam = inv(T_world_ref) @ T_world_cam`` (same order)."""
    T_ref_world = invert(np.asarray(T_world_cam[reference_index], dtype=np.float64))
    out = [T_ref_world @ np.asarray(T, dtype=np.float64) for T in T_world_cam]
    out[reference_index] = np.eye(4)
    return out


def _orthonormalize(T: FloatArray) -> FloatArray:
    """A 4x4 whose rotation block is projected onto SO(3) (network outputs are only near-rigid)."""
    M = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = M[:3, 3]
    return out


def estimate_from_outputs(
    batch: RigBatch,
    views: list[ViewInput],
    outputs: list[dict[str, Any]],
    sigma_rot_deg: float,
    sigma_trans_m: float,
) -> PriorEstimate:
    """A metric :class:`PriorEstimate` from MapAnything's per-view outputs (numpy, as
    :func:`run_mapanything` returns them: ``camera_poses`` 4x4 cam2world, optional ``depth_z``
    (H', W') and ``intrinsics`` 3x3 in network pixels). ``views[0]`` is the reference."""
    n = len(batch.camera_ids)
    if len(views) != n or len(outputs) != n or views[0].camera != batch.reference:
        raise ValueError("estimate_from_outputs: expected one view and output per camera, reference first")
    T_in = poses_from_cam2world([_orthonormalize(o["camera_poses"]) for o in outputs], 0)
    T_ref_cam: list[FloatArray] = [np.eye(4) for _ in range(n)]
    depth: list[FloatArray | None] = [None] * n
    intrinsics: dict[str, list[list[float]]] = {}
    scaling: list[float] = []
    for v, o, T in zip(views, outputs, T_in, strict=True):
        c = v.camera
        T_ref_cam[c] = T
        imgs = batch.images[c]
        assert imgs is not None
        h, w = imgs[0].shape[:2]
        if o.get("depth_z") is not None:
            depth[c] = resample_to_camera(np.asarray(o["depth_z"]), v.geometry, w, h)
        if o.get("intrinsics") is not None:
            intrinsics[batch.camera_ids[c]] = unmap_intrinsics(
                np.asarray(o["intrinsics"]), v.geometry
            ).tolist()
        if o.get("metric_scaling_factor") is not None:
            scaling.append(float(np.asarray(o["metric_scaling_factor"]).ravel()[0]))
    stats: dict[str, Any] = {
        "network_intrinsics": intrinsics,
        "input_size": [views[0].geometry.width, views[0].geometry.height],
        "depth_inputs": [batch.camera_ids[v.camera] for v in views if v.depth is not None],
    }
    if scaling:
        stats["metric_scaling_factor"] = scaling[0]
    return PriorEstimate(
        T_ref_cam=T_ref_cam,
        sigma_rot_deg=[0.0 if c == batch.reference else sigma_rot_deg for c in range(n)],
        sigma_trans_m=[0.0 if c == batch.reference else sigma_trans_m for c in range(n)],
        metric=True,
        depth=depth if any(d is not None for d in depth) else None,
        stats=stats,
    )


# --------------------------------------------------------------------------------------------
# the MapAnything API boundary


def _import_mapanything() -> Any:
    try:
        from mapanything.models import MapAnything
    except ImportError as exc:
        raise PriorError(MAPANYTHING_INSTALL) from exc
    return MapAnything


def load_mapanything_model(checkpoint: Path, device: str) -> Any:
    """MapAnything from local files only, in eval mode on ``device``. Assumes (module docstring):
    ``MapAnything.from_pretrained(folder)`` for a folder saved by ``save_pretrained`` (or the
    ``model.safetensors`` inside one); for another checkpoint file, ``MapAnything(**config)`` with
    the ``config.json`` beside it, then ``load_state_dict(strict=True)``."""
    torch = import_torch(device)
    MapAnything = _import_mapanything()
    folder = checkpoint if checkpoint.is_dir() else checkpoint.parent
    config_path = folder / "config.json"
    if not config_path.is_file():
        raise PriorError(
            f"--backbone-checkpoint: {checkpoint}: expected a MapAnything folder (config.json + "
            "model.safetensors, as save_pretrained writes it) or a checkpoint file with a "
            "config.json beside it"
        )
    try:
        if checkpoint.is_dir() or checkpoint.name == "model.safetensors":
            model = MapAnything.from_pretrained(str(folder), local_files_only=True)
        else:
            config = json.loads(config_path.read_text())
            model = MapAnything(**config)
            model.load_state_dict(dict(load_checkpoint(checkpoint)), strict=True)
    except PriorError:
        raise
    except Exception as exc:
        raise PriorError(f"--backbone-checkpoint: {checkpoint}: could not load MapAnything ({exc})") from exc
    return model.eval().to(torch.device(device))


def run_mapanything(model: Any, views: list[ViewInput], device: str) -> list[dict[str, Any]]:
    """Run ``model.infer`` on our views; per view a dict of numpy arrays (batch dim dropped):
    ``camera_poses`` (4, 4) cam2world, ``depth_z`` (H', W'), ``intrinsics`` (3, 3),
    ``metric_scaling_factor`` (1,). Assumes ``preprocess_inputs`` and ``infer`` as in the module
    docstring."""
    torch = import_torch(device)
    try:
        from mapanything.utils.image import preprocess_inputs
    except ImportError as exc:
        raise PriorError(MAPANYTHING_INSTALL) from exc
    raw = []
    for v in views:
        # numpy in: preprocess_inputs takes (H, W, 3) uint8 arrays as [0, 255] whatever their content
        view: dict[str, Any] = {"img": v.image_rgb, "intrinsics": v.K.astype(np.float32)}
        if v.depth is not None:
            view["depth_z"] = v.depth
            view["is_metric_scale"] = torch.tensor([True])
        raw.append(view)
    W, H = views[0].geometry.width, views[0].geometry.height
    processed = preprocess_inputs(raw, resize_mode="fixed_size", size=(W, H))
    cuda = device.startswith("cuda")
    preds = model.infer(
        processed,
        memory_efficient_inference=False,
        use_amp=cuda,
        amp_dtype="bf16",
        apply_mask=True,
        mask_edges=True,
    )

    def arr(x: Any) -> Any:
        return x.detach().float().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)

    out = []
    for p in preds:
        o: dict[str, Any] = {"camera_poses": arr(p["camera_poses"])[0].astype(np.float64)}
        if "depth_z" in p:
            o["depth_z"] = arr(p["depth_z"])[0].reshape(H, W).astype(np.float64)
        if "intrinsics" in p:
            o["intrinsics"] = arr(p["intrinsics"])[0].astype(np.float64)
        if "metric_scaling_factor" in p:
            o["metric_scaling_factor"] = arr(p["metric_scaling_factor"]).ravel()
        out.append(o)
    return out


# --------------------------------------------------------------------------------------------
# the provider


class MapAnythingPrior:
    """Metric initial poses from MapAnything on frame 0 of every camera (reference first), with
    our intrinsics and, where present, the sensor depth as inputs."""

    name = "mapanything"
    sigma_rot_deg = 2.0
    sigma_trans_m = 0.1

    def __init__(self, checkpoint: Path, device: str = "cpu") -> None:
        checkpoint = Path(checkpoint)
        if not checkpoint.exists():
            raise PriorError(f"--backbone-checkpoint: {checkpoint}: no such file")
        if device != "cpu" and not device.startswith("cuda"):
            raise PriorError(f"--device: expected 'cpu' or 'cuda', got {device!r}")
        self.checkpoint = checkpoint
        self.device = device
        self._model: Any = None
        self.load_s = 0.0

    def load(self) -> Any:
        """Import torch and MapAnything and load the model (cached)."""
        if self._model is None:
            t0 = time.perf_counter()
            self._model = load_mapanything_model(self.checkpoint, self.device)
            self.load_s = time.perf_counter() - t0
            log.info("MapAnything: loaded %s in %.1f s", self.checkpoint, self.load_s)
        return self._model

    def estimate(self, batch: RigBatch) -> PriorEstimate:
        t_start = time.perf_counter()
        n = len(batch.camera_ids)
        order = [batch.reference] + [c for c in range(n) if c != batch.reference]
        views = build_views(batch, order)
        model = self.load()
        t0 = time.perf_counter()
        outputs = run_mapanything(model, views, self.device)
        forward_s = time.perf_counter() - t0
        est = estimate_from_outputs(batch, views, outputs, self.sigma_rot_deg, self.sigma_trans_m)
        est.stats.update(
            prior=self.name,
            load_s=self.load_s,
            forward_s=forward_s,
            seconds=time.perf_counter() - t_start,
            device=self.device,
        )
        return est
