"""Turning a ``gmac-scene/1`` folder into checked batches for one rig (no I/O with the service).

The SDK reads the folder itself (``scene.json`` plus the files it names) and sends the image and
depth files as they are: PNG/JPEG images, 16-bit PNG depths with the scene's ``depth_scale``. The
service decodes them exactly as the library would have, so nothing is decoded here and the SDK
needs neither ``gmac_graph`` nor an image library for a scene.

``scene.json``::

    {"format": "gmac-scene/1", "reference": cam id, "depth_scale": units per metre (default 1000),
     "cameras": [{"id", "width", "height", "K"}, ...],
     "frames": [{"t": s, "images": {cam: path}, "depths": {cam: path}}, ...],
     "priors": {cam: 4x4 T_ref_cam} (optional)}
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from gmac_client.encoding import PreparedBatch, check_against_rig, check_pose, prepare_batch
from gmac_client.errors import GmacArgumentError
from gmac_client.models import Rig

SCENE_FORMAT = "gmac-scene/1"


def _fail(where: str, message: str) -> GmacArgumentError:
    return GmacArgumentError(f"path: {where}: {message}")


def _read(root: Path, rel: Any, where: str) -> bytes:
    if not isinstance(rel, str) or not rel:
        raise _fail(where, f"expected a path relative to the scene folder, got {rel!r:.60}")
    path = root / rel
    try:
        return path.read_bytes()
    except OSError as exc:
        raise _fail(where, f"cannot read {path} ({exc.strerror or exc})") from exc


def read_scene(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed ``scene.json`` of the folder (or file) at ``path``, structure checked, with
    ``root`` (the folder) added. Raises :class:`GmacArgumentError` naming the field at fault."""
    root = Path(path)
    file = root / "scene.json" if root.is_dir() else root
    if not file.is_file():
        raise GmacArgumentError(f"path: {file}: file not found (expected a {SCENE_FORMAT} scene.json)")
    try:
        doc = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise GmacArgumentError(f"path: {file}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise GmacArgumentError(f"path: {file}: expected a JSON object")
    if doc.get("format") != SCENE_FORMAT:
        raise _fail("format", f"expected {SCENE_FORMAT!r}, got {doc.get('format')!r:.40}")
    cams = doc.get("cameras")
    if not isinstance(cams, list) or not all(
        isinstance(c, dict) and isinstance(c.get("id"), str) for c in cams
    ):
        raise _fail("cameras", "expected a list of {id, width, height, K}")
    ids = [c["id"] for c in cams]
    if doc.get("reference") not in ids:
        raise _fail("reference", f"expected one of the camera ids {ids}, got {doc.get('reference')!r:.40}")
    scale = doc.get("depth_scale", 1000.0)
    if (
        isinstance(scale, bool)
        or not isinstance(scale, int | float)
        or not math.isfinite(scale)
        or scale <= 0
    ):
        raise _fail("depth_scale", f"expected a positive number (units per metre), got {scale!r:.40}")
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise _fail("frames", "expected a non-empty list of frames")
    for n, fr in enumerate(frames):
        if not isinstance(fr, dict) or not isinstance(fr.get("images"), dict):
            raise _fail(f"frames[{n}]", "expected an object with images {camera id: path}")
        if not isinstance(fr.get("depths") or {}, dict):
            raise _fail(f"frames[{n}].depths", "expected an object {camera id: path}")
        for kind in ("images", "depths"):
            for cid in fr.get(kind) or {}:
                if cid not in ids:
                    raise _fail(f"frames[{n}].{kind}.{cid}", f"unknown camera id (cameras are {ids})")
        t = fr.get("t", float(n))
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise _fail(f"frames[{n}].t", f"expected a number, got {t!r:.40}")
    priors = doc.get("priors")
    if priors is not None:
        if not isinstance(priors, dict):
            raise _fail("priors", "expected an object {camera id: 4x4 T_ref_cam}")
        for cid in priors:
            if cid not in ids:
                raise _fail(f"priors.{cid}", f"unknown camera id (cameras are {ids})")
    return {**doc, "root": file.parent, "depth_scale": float(scale)}


def prepare_scene(path: str | os.PathLike[str], rig: Rig) -> list[PreparedBatch]:
    """Load the scene at ``path`` and check every frame against ``rig``, before anything is sent.

    Frames keep their order; the files go as they are, and the scene's ``priors`` (re-expressed in
    the rig's reference camera if the scene's reference differs) go with the first frame only.
    """
    if not isinstance(path, str | os.PathLike):
        raise GmacArgumentError(f"path: expected a path to a {SCENE_FORMAT} folder, got {path!r:.60}")
    doc = read_scene(path)
    root: Path = doc["root"]
    scene_sizes = {c["id"]: (c.get("width"), c.get("height")) for c in doc["cameras"]}
    rig_sizes = {c.id: (c.width, c.height) for c in rig.cameras}
    if set(scene_sizes) != set(rig_sizes):
        raise GmacArgumentError(
            f"path: the scene's cameras {list(scene_sizes)} are not "
            f"rig {rig.id!r}'s cameras {list(rig_sizes)}"
        )
    for cid, size in scene_sizes.items():
        if size != rig_sizes[cid]:
            W, H = rig_sizes[cid]
            raise GmacArgumentError(
                f"path: camera {cid} is {size[0]}x{size[1]} in the scene but {W}x{H} in rig {rig.id!r}"
            )
    priors: dict[str, np.ndarray] | None = None
    if doc.get("priors"):
        try:
            priors = {cid: check_pose(f"priors[{cid!r}]", T) for cid, T in doc["priors"].items()}
        except GmacArgumentError as exc:
            raise GmacArgumentError(f"path: {exc.message}") from exc
        if doc["reference"] != rig.reference:
            if rig.reference not in priors:
                raise GmacArgumentError(
                    f"path: priors: given in the scene's reference {doc['reference']!r} without a prior for "
                    f"rig {rig.id!r}'s reference {rig.reference!r}, so they cannot be re-expressed"
                )
            T_rref_sref = np.linalg.inv(priors[rig.reference])
            priors = {cid: T_rref_sref @ T for cid, T in priors.items()}
            priors[rig.reference] = np.eye(4)
    batches: list[PreparedBatch] = []
    for n, frame in enumerate(doc["frames"]):
        where = f"frames[{n}]"
        images = {cid: _read(root, rel, f"{where}.images.{cid}") for cid, rel in frame["images"].items()}
        depths = {
            cid: _read(root, rel, f"{where}.depths.{cid}") for cid, rel in (frame.get("depths") or {}).items()
        }
        try:
            batch = prepare_batch(
                images,
                depths or None,
                float(frame.get("t", float(n))),
                priors if n == 0 else None,
                color_order="bgr",
                depth_scale={cid: doc["depth_scale"] for cid in depths} or None,
            )
            check_against_rig(batch, rig.cameras, rig.id)
        except GmacArgumentError as exc:
            raise GmacArgumentError(f"path: {where}: {exc.message}") from exc
        batches.append(batch)
    return batches
