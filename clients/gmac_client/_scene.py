"""Turning a ``gmac-scene/1`` folder into checked batches for one rig (no I/O with the service)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gmac_client.encoding import PreparedBatch, check_against_rig, prepare_batch
from gmac_client.errors import GmacArgumentError
from gmac_client.models import Rig


def prepare_scene(path: str | os.PathLike[str], rig: Rig) -> list[PreparedBatch]:
    """Load the scene at ``path`` and check every frame against ``rig``, before anything is sent.

    Frames keep their order; images are BGR (as loaded), depths in metres, and the scene's
    ``priors`` (re-expressed in the rig's reference camera if the scene's reference differs) go
    with the first frame only.
    """
    if not isinstance(path, str | os.PathLike):
        raise GmacArgumentError(f"path: expected a path to a gmac-scene/1 folder, got {path!r:.60}")
    from gmac_graph.scene import SceneError, load_scene  # heavy (gtsam): only when used

    try:
        scene = load_scene(Path(path))
    except SceneError as exc:
        raise GmacArgumentError(f"path: {exc}") from exc
    rig_sizes = {c.id: (c.width, c.height) for c in rig.cameras}
    if set(scene.camera_ids) != set(rig_sizes):
        raise GmacArgumentError(
            f"path: the scene's cameras {scene.camera_ids} are not rig {rig.id!r}'s cameras {list(rig_sizes)}"
        )
    for cam in scene.cameras:
        if (cam.width, cam.height) != rig_sizes[cam.id]:
            W, H = rig_sizes[cam.id]
            raise GmacArgumentError(
                f"path: camera {cam.id} is {cam.width}x{cam.height} in the scene "
                f"but {W}x{H} in rig {rig.id!r}"
            )
    priors: dict[str, np.ndarray] | None = None
    if scene.priors:
        priors = dict(scene.priors)
        if scene.reference != rig.reference:
            if rig.reference not in priors:
                raise GmacArgumentError(
                    f"path: priors: given in the scene's reference {scene.reference!r} without a prior for "
                    f"rig {rig.id!r}'s reference {rig.reference!r}, so they cannot be re-expressed"
                )
            T_sref_rref = priors[rig.reference]
            T_rref_sref = np.linalg.inv(T_sref_rref)
            priors = {cid: T_rref_sref @ T for cid, T in priors.items()}
            priors[rig.reference] = np.eye(4)
    batches: list[PreparedBatch] = []
    for n, frame in enumerate(scene.frames):
        try:
            batch = prepare_batch(
                frame.images,
                frame.depths or None,
                frame.t,
                priors if n == 0 else None,
                color_order="bgr",
            )
            check_against_rig(batch, rig.cameras, rig.id)
        except GmacArgumentError as exc:
            raise GmacArgumentError(f"path: frames[{n}]: {exc.message}") from exc
        batches.append(batch)
    return batches
