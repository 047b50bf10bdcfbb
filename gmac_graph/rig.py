"""The types that the solve, the engine and the priors share: a batch of synchronized frames,
pose keys, a prior's poses and covariance summaries. Everything above imports them from here."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.io.scene import Scene
from gmac_graph.measure.depth import DepthStack

FloatArray = NDArray[np.float64]


def pose_key(index: int) -> int:
    """The batch solve's variable of camera ``index``."""
    return int(gtsam.symbol("x", index))


@dataclass
class RigBatch:
    """A batch of synchronized frames: per camera its intrinsics, depth stack (None without
    depth) and BGR images per frame (None without images)."""

    camera_ids: list[str]
    K: list[FloatArray]
    reference: int
    depths: list[DepthStack | None]
    images: list[list[NDArray[np.uint8]] | None]
    n_frames: int


def batch_from_scene(scene: Scene, options: Any = None, frames: list[int] | None = None) -> RigBatch:
    """Stack a scene's frames (all, or the listed ones) per camera, each resampled into the
    camera's pinhole view (lens undone, depth registered to colour: :mod:`gmac_graph.measure.lens`);
    the batch's ``K`` are the views'. ``options`` is accepted for older callers and ignored."""
    idx = list(range(len(scene.frames))) if frames is None else frames
    depths: list[DepthStack | None] = []
    images: list[list[NDArray[np.uint8]] | None] = []
    for cam in scene.cameras:
        view = cam.view
        maps = [view.depth(scene.frames[f].depths[cam.id]) for f in idx if cam.id in scene.frames[f].depths]
        depths.append(DepthStack(raw=np.stack(maps)) if len(maps) == len(idx) else None)
        imgs = [view.image(scene.frames[f].images[cam.id]) for f in idx if cam.id in scene.frames[f].images]
        images.append(imgs if len(imgs) == len(idx) else None)
    return RigBatch(
        camera_ids=scene.camera_ids,
        K=view_intrinsics(scene),
        reference=scene.camera_ids.index(scene.reference),
        depths=depths,
        images=images,
        n_frames=len(idx),
    )


def view_intrinsics(scene: Scene) -> list[FloatArray]:
    """Each camera's ``K`` as the solve sees it: that of its pinhole view."""
    return [c.view.K for c in scene.cameras]


def rig_batch(
    camera_ids: list[str],
    K: list[FloatArray],
    reference: int,
    depths: list[FloatArray | None],
    images: list[NDArray[np.uint8] | None] | None = None,
) -> RigBatch:
    """One synchronized capture as a batch: per camera a (H, W) depth map in metres (0 invalid;
    None without depth) and optionally a BGR image."""
    imgs = images if images is not None else [None] * len(camera_ids)
    return RigBatch(
        camera_ids=list(camera_ids),
        K=list(K),
        reference=reference,
        depths=[None if d is None else DepthStack(raw=np.asarray(d, dtype=np.float64)[None]) for d in depths],
        images=[None if im is None else [im] for im in imgs],
        n_frames=1,
    )


def concat_batches(batches: list[RigBatch]) -> RigBatch:
    """Frames of several batches of one rig as one batch."""
    if len(batches) == 1:
        return batches[0]
    first = batches[0]
    depths: list[DepthStack | None] = []
    images: list[list[NDArray[np.uint8]] | None] = []
    for c in range(len(first.camera_ids)):
        ds = [b.depths[c] for b in batches]
        depths.append(
            None
            if any(d is None for d in ds)
            else DepthStack(raw=np.concatenate([d.raw for d in ds if d is not None]))
        )
        ims = [b.images[c] for b in batches]
        images.append(None if any(i is None for i in ims) else [im for i in ims if i is not None for im in i])
    return RigBatch(
        camera_ids=first.camera_ids,
        K=first.K,
        reference=first.reference,
        depths=depths,
        images=images,
        n_frames=sum(b.n_frames for b in batches),
    )


@dataclass
class PriorEstimate:
    """Initial poses for a batch: per camera ``T_ref_cam`` (the batch's reference at the
    identity), a 1-sigma rotation (deg) and translation (m) (``inf`` for a camera the provider
    could not place), whether translations are metric, and optionally a depth map per camera
    (metres, or the network's units when not metric)."""

    T_ref_cam: list[FloatArray]
    sigma_rot_deg: list[float]
    sigma_trans_m: list[float]
    metric: bool
    depth: list[FloatArray | None] | None = None
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def placed(self) -> list[bool]:
        return [bool(np.isfinite(s)) for s in self.sigma_trans_m]


def sigmas_from_cov(cov: FloatArray) -> tuple[float, float]:
    """1-sigma (largest axis) rotation in degrees and translation in metres of a 6x6 [rot, trans]
    covariance."""
    if not np.all(np.isfinite(cov)):
        return float("nan"), float("nan")
    rot = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0))))
    trans = float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:]).max(), 0.0)))
    return rot, trans
