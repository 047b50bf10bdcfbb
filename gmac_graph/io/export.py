"""A ``gmac-calibration/1`` document in the formats rig users load: plain JSON, OpenCV
FileStorage YAML, a Kalibr camchain and a COLMAP rig configuration (text), and a Rerun recording
(:func:`to_rerun`, a binary ``.rrd`` file; needs the ``rerun`` extra).

Conventions: the calibration holds ``T_ref_cam`` (camera-to-reference, OpenCV camera axes,
metres); ``T_cam_ref`` is its inverse. Intrinsics are not part of a calibration, so they come from
the scene (``K``, ``width``, ``height``, optional ``dist`` of the ``dist_model``: OpenCV radtan
[k1, k2, p1, p2, k3, ...] or fisheye [k1, k2, k3, k4], written in each format's own terms); the
formats listed in :data:`NEEDS_INTRINSICS` cannot be written without one. Cameras are written in
the calibration's order with the reference moved first.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import backproject, invert
from gmac_graph.io.scene import Calibration, Camera, Scene

FloatArray = NDArray[np.float64]

EXPORT_FORMATS = ("json", "opencv-yaml", "kalibr", "colmap-rig")
NEEDS_INTRINSICS = frozenset({"opencv-yaml", "kalibr"})
FILE_FORMATS = ("rerun",)  # binary: written to a file by their own function, not returned as text


class ExportError(ValueError):
    """A calibration that cannot be written in the asked format; the message says why."""


# --------------------------------------------------------------------------------------------
# rotations


def quaternion_from_rotation(R: FloatArray) -> FloatArray:
    """Unit quaternion ``[w, x, y, z]`` (w-first, Hamilton, ``w >= 0``) of a (3, 3) rotation
    matrix, by Shepperd's method: the largest of ``w, x, y, z`` is found from the diagonal first,
    so no branch divides by a small number."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"rotation: expected a (3, 3) matrix, got shape {R.shape}")
    tr = float(np.trace(R))
    diag = (tr, float(R[0, 0]), float(R[1, 1]), float(R[2, 2]))
    k = int(np.argmax(diag))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = [(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 - R[0, 0] + R[1, 1] - R[2, 2], 0.0))
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 - R[0, 0] - R[1, 1] + R[2, 2], 0.0))
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4]
    out = np.asarray(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    if out[0] < 0:  # q and -q are the same rotation; COLMAP and most tools print w >= 0
        out = -out
    return out


def rotation_from_quaternion(q: Any) -> FloatArray:
    """(3, 3) rotation matrix of a quaternion ``[w, x, y, z]`` (normalized first)."""
    v = np.asarray(q, dtype=np.float64)
    if v.shape != (4,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise ValueError(f"quaternion: expected 4 finite numbers [w, x, y, z], got {q!r:.80}")
    w, x, y, z = v / np.linalg.norm(v)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# --------------------------------------------------------------------------------------------
# shared checks


def camera_order(calib: Calibration) -> list[str]:
    """The calibration's camera ids in its order, the reference moved first."""
    if calib.reference not in calib.cameras:
        raise ExportError(
            f"calibration: reference {calib.reference!r} has no entry in cameras ({', '.join(calib.cameras)})"
        )
    return [calib.reference] + [c for c in calib.cameras if c != calib.reference]


def scene_cameras(calib: Calibration, scene: Scene | None) -> dict[str, Camera]:
    """The scene's camera of every calibrated camera ({} without a scene); raises
    :class:`ExportError` when the calibration has cameras the scene lacks."""
    if scene is None:
        return {}
    missing = [c for c in calib.cameras if c not in scene.camera_ids]
    if missing:
        raise ExportError(
            f"--scene: cameras {', '.join(scene.camera_ids)} do not match the calibration's: no camera "
            f"{', '.join(missing)} in the scene"
        )
    return {c: scene.camera(c) for c in calib.cameras}


def _dist5(cam: Camera) -> FloatArray:
    """The radtan coefficients padded to at least 5 (zeros without a lens; a fisheye's as given)."""
    if cam.dist is None:
        return np.zeros(5)
    d = np.asarray(cam.dist, dtype=np.float64)
    return d if cam.dist_model == "fisheye" or len(d) >= 5 else np.concatenate([d, np.zeros(5 - len(d))])


def _poses(calib: Calibration) -> dict[str, FloatArray]:
    """Poses re-expressed in the reference camera's frame (a no-op when, as the format says,
    the reference pose is the identity)."""
    T_cam0_ref = invert(calib.cameras[calib.reference].T_ref_cam)
    return {cid: T_cam0_ref @ est.T_ref_cam for cid, est in calib.cameras.items()}


# --------------------------------------------------------------------------------------------
# writers


def _dumps(obj: Any, indent: str = "") -> str:
    """JSON with one line per matrix row: lists of numbers stay on one line, other containers
    are indented by one space per level; floats keep full precision (``repr``)."""
    inner = indent + " "
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{inner}{json.dumps(str(k))}: {_dumps(v, inner)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(obj, list | tuple):
        if all(not isinstance(v, dict | list | tuple) for v in obj):
            return json.dumps(list(obj))
        return "[\n" + ",\n".join(inner + _dumps(v, inner) for v in obj) + "\n" + indent + "]"
    return json.dumps(obj)


def to_json(calib: Calibration, scene: Scene | None = None) -> str:
    """``{"reference", "cameras": {id: {T_ref_cam, T_cam_ref, K?, dist?, width?, height?}}}``."""
    order = camera_order(calib)
    cams = scene_cameras(calib, scene)
    poses = _poses(calib)
    out: dict[str, Any] = {"reference": calib.reference, "cameras": {}}
    for cid in order:
        entry: dict[str, Any] = {"T_ref_cam": poses[cid].tolist(), "T_cam_ref": invert(poses[cid]).tolist()}
        if cid in cams:
            cam = cams[cid]
            entry["K"] = cam.K.tolist()
            if cam.dist is not None:
                entry["dist"] = cam.dist.tolist()
                entry["dist_model"] = cam.dist_model
            entry["width"], entry["height"] = cam.width, cam.height
        out["cameras"][cid] = entry
    return _dumps(out) + "\n"


def opencv_key(cam_id: str) -> str:
    """A FileStorage key prefix for a camera id: OpenCV keys take only ``[A-Za-z0-9_-]`` and must
    start with a letter or ``_``, so other characters become ``_`` and a leading digit or ``-``
    gets a ``_`` in front."""
    key = re.sub(r"[^A-Za-z0-9_-]", "_", cam_id)
    return key if re.match(r"[A-Za-z_]", key) else "_" + key


def to_opencv_yaml(calib: Calibration, scene: Scene) -> str:
    """An OpenCV FileStorage YAML written by ``cv2.FileStorage`` itself: ``reference``,
    ``cameras`` (ids), ``camera_keys`` (the key prefix of each id, see :func:`opencv_key`) and per
    camera ``<key>_T_ref_cam`` (4x4), ``<key>_K`` (3x3), ``<key>_dist`` (1xN: 1x5 zeros when
    unknown, 1x4 for a fisheye), ``<key>_dist_model`` (``radtan`` or ``fisheye``) and
    ``<key>_image_size`` ([width, height])."""
    order = camera_order(calib)
    cams = scene_cameras(calib, scene)
    poses = _poses(calib)
    keys: dict[str, str] = {}
    for cid in order:
        key = opencv_key(cid)
        while key in keys.values():  # ids differing only in replaced characters
            key += "_"
        keys[cid] = key
    fs = cv2.FileStorage("calibration.yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("reference", calib.reference)
    for name, values in (("cameras", order), ("camera_keys", [keys[c] for c in order])):
        fs.startWriteStruct(name, cv2.FileNode_SEQ)
        for v in values:
            fs.write("", v)
        fs.endWriteStruct()
    for cid in order:
        cam, key = cams[cid], keys[cid]
        fs.write(f"{key}_T_ref_cam", np.ascontiguousarray(poses[cid]))
        fs.write(f"{key}_K", np.ascontiguousarray(cam.K))
        d = _dist5(cam)
        fs.write(f"{key}_dist", d.reshape(1, len(d)))
        fs.write(f"{key}_dist_model", cam.dist_model)
        fs.startWriteStruct(f"{key}_image_size", cv2.FileNode_SEQ | cv2.FileNode_FLOW)
        fs.write("", int(cam.width))
        fs.write("", int(cam.height))
        fs.endWriteStruct()
    text: str = fs.releaseAndGetString()
    return text


def _num(x: float) -> str:
    """A float with full precision (shortest repr that reads back exactly)."""
    return repr(float(x))


def _flow(values: Any) -> str:
    return "[" + ", ".join(_num(v) for v in values) + "]"


def to_kalibr(calib: Calibration, scene: Scene) -> str:
    """A Kalibr camchain YAML: ``cam0`` (the reference), ``cam1``, ... each with a pinhole-radtan
    model from the scene (pinhole-equidistant for a fisheye lens) and, from ``cam1`` on,
    ``T_cn_cnm1 = T_cam_n_ref @ T_ref_cam_{n-1}``
    (maps points of the previous camera into this one). Kalibr's radtan has [k1, k2, r1, r2]:
    a non-zero k3 cannot be written and is named in a comment; skew is dropped likewise."""
    order = camera_order(calib)
    cams = scene_cameras(calib, scene)
    poses = _poses(calib)
    lines = [f"# Kalibr camchain written by gmac export (reference camera {calib.reference})"]
    for n, cid in enumerate(order):
        cam = cams[cid]
        K, d = cam.K, _dist5(cam)
        lines.append(f"cam{n}:")
        if n > 0:
            T_cn_cnm1 = invert(poses[cid]) @ poses[order[n - 1]]
            lines.append("  T_cn_cnm1:")
            lines += [f"  - {_flow(row)}" for row in T_cn_cnm1]
        fisheye = cam.dist_model == "fisheye"
        lines += [
            "  camera_model: pinhole",
            f"  intrinsics: {_flow([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])}",
            f"  distortion_model: {'equidistant' if fisheye else 'radtan'}",
            f"  distortion_coeffs: {_flow(d[:4])}",
            f"  resolution: [{int(cam.width)}, {int(cam.height)}]",
            f"  rostopic: /{cid}/image_raw",
        ]
        if not fisheye and np.any(d[4:]):
            lines.append(f"  # {_flow(d[4:])} (k3 and on) not written: radtan has 4 coefficients")
        if K[0, 1] != 0:
            lines.append(f"  # skew K[0][1] = {_num(K[0, 1])} not written: pinhole has none")
    return "\n".join(lines) + "\n"


def to_colmap_rig(calib: Calibration, scene: Scene | None = None) -> str:
    """COLMAP's rig configuration (what ``colmap rig_configurator --rig_config_path`` reads): one
    rig whose cameras have ``image_prefix`` ``<id>/``; the reference is ``ref_sensor``, the others
    carry ``cam_from_rig`` = ``T_cam_ref`` as a w-first quaternion and a translation (m). With a
    scene, each camera also gets ``camera_model_name``/``camera_params``; COLMAP puts the centre of
    the top-left pixel at (0.5, 0.5) where this project puts it at (0, 0), so cx and cy gain 0.5."""
    order = camera_order(calib)
    cams = scene_cameras(calib, scene)
    poses = _poses(calib)
    entries: list[dict[str, Any]] = []
    for cid in order:
        entry: dict[str, Any] = {"image_prefix": f"{cid}/"}
        if cid == calib.reference:
            entry["ref_sensor"] = True
        else:
            T_cam_ref = invert(poses[cid])
            entry["cam_from_rig_rotation"] = quaternion_from_rotation(T_cam_ref[:3, :3]).tolist()
            entry["cam_from_rig_translation"] = T_cam_ref[:3, 3].tolist()
        if cid in cams:
            cam = cams[cid]
            K, d = cam.K, _dist5(cam)
            pinhole = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
            if cam.dist_model == "fisheye":
                entry["camera_model_name"], params = "OPENCV_FISHEYE", pinhole + list(d[:4])
            elif not np.any(d):
                entry["camera_model_name"], params = "PINHOLE", pinhole
            elif not np.any(d[4:]):
                entry["camera_model_name"], params = "OPENCV", pinhole + list(d[:4])
            else:  # FULL_OPENCV: k1, k2, p1, p2, k3, k4, k5, k6 (thin-prism terms have no place)
                full = np.zeros(8)
                full[: min(8, len(d))] = d[:8]
                entry["camera_model_name"], params = "FULL_OPENCV", pinhole + list(full)
            entry["camera_params"] = [float(p) for p in params]
        entries.append(entry)
    return _dumps([{"cameras": entries}]) + "\n"


def export_calibration(calib: Calibration, fmt: str, scene: Scene | None = None) -> str:
    """The calibration as text in format ``fmt`` (one of :data:`EXPORT_FORMATS`); intrinsics from
    ``scene``, which the formats in :data:`NEEDS_INTRINSICS` require. Raises :class:`ExportError`."""
    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"--format: unknown format {fmt!r} (expected one of {', '.join(EXPORT_FORMATS)})")
    if fmt in NEEDS_INTRINSICS and scene is None:
        raise ExportError(
            f"--scene: format {fmt} needs the cameras' intrinsics (K, size, distortion): pass "
            "--scene DIR with the rig's gmac-scene/1 folder"
        )
    if fmt == "json":
        return to_json(calib, scene)
    if fmt == "opencv-yaml":
        assert scene is not None
        return to_opencv_yaml(calib, scene)
    if fmt == "kalibr":
        assert scene is not None
        return to_kalibr(calib, scene)
    return to_colmap_rig(calib, scene)


# --------------------------------------------------------------------------------------------
# a Rerun recording


def to_rerun(
    calib: Calibration,
    path: Path,
    scene: Scene | None = None,
    versions: list[dict[str, Any]] | None = None,
    stride: int = 4,
) -> Path:
    """A Rerun recording (``.rrd``) of the rig at ``path``. Entity ``world`` is the reference
    camera's frame (OpenCV axes, ``RDF``); under it ``world/<id>`` holds each camera's
    ``T_ref_cam`` as a transform, ``world/<id>/image`` its pinhole (the frustum: the scene's K and
    size, a 60 x 45 deg 640 x 480 camera without one) and its first frame's image, and
    ``world/<id>/points`` the first frame's depth lifted in the camera's frame (every ``stride``-th
    pixel, coloured by the image where there is one), so the clouds sit where the calibration puts
    them; ``world/<id>/uncertainty`` is the 2-sigma position ellipsoid of its covariance (camera
    axes). With ``versions`` (the service's history, as :func:`gmac_graph.report.parse_history`
    returns it) the transforms are logged per version on the ``version`` timeline, the
    calibration's own after the last. Raises :class:`ExportError` without rerun-sdk."""
    try:
        import rerun as rr
    except ImportError as exc:
        raise ExportError("--format rerun: needs the rerun-sdk package (pip install 'gmac[rerun]')") from exc
    order = camera_order(calib)
    cams = scene_cameras(calib, scene)
    poses = _poses(calib)
    rec = rr.RecordingStream("gmac")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RDF, static=True)

    def pose(entity: str, T: FloatArray, static: bool) -> None:
        rec.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=static)

    last = -1
    for v in versions or []:
        rec.set_time("version", sequence=int(v["version"]))
        T0 = (
            invert(v["cameras"][calib.reference]["T_ref_cam"])
            if calib.reference in v["cameras"]
            else np.eye(4)
        )
        for cid in order:
            if cid in v["cameras"]:
                pose(f"world/{cid}", T0 @ v["cameras"][cid]["T_ref_cam"], static=False)
        last = max(last, int(v["version"]))
    if versions:
        rec.set_time("version", sequence=last + 1)
    for cid in order:
        pose(f"world/{cid}", poses[cid], static=not versions)
        cam = cams.get(cid)
        view = cam.view if cam is not None else None  # the pinhole view: the lens undone
        K = (
            view.K
            if view is not None
            else np.array([[554.0, 0.0, 319.5], [0.0, 554.0, 239.5], [0.0, 0.0, 1.0]])
        )
        size = (view.width, view.height) if view is not None else (640, 480)
        rec.log(f"world/{cid}/image", rr.Pinhole(image_from_camera=K, resolution=size), static=True)
        C = np.asarray(calib.cameras[cid].cov, dtype=np.float64)[3:, 3:]
        if np.all(np.isfinite(C)):
            w, V = np.linalg.eigh((C + C.T) / 2)
            V[:, 2] *= np.sign(np.linalg.det(V))  # a rotation
            q = quaternion_from_rotation(V)
            half = 2.0 * np.sqrt(np.clip(w, 0.0, None))
            ell = rr.Ellipsoids3D(half_sizes=[half], quaternions=[rr.Quaternion(xyzw=[*q[1:], q[0]])])
            rec.log(f"world/{cid}/uncertainty", ell, static=True)
        frame = scene.frames[0] if scene is not None and scene.frames else None
        if cam is None or frame is None or cid not in frame.depths:
            continue
        assert view is not None
        D = view.depth(frame.depths[cid])
        img = view.image(frame.images[cid]) if cid in frame.images else None
        rows, cols = (g.reshape(-1) for g in np.mgrid[0 : D.shape[0] : stride, 0 : D.shape[1] : stride])
        ok = D[rows, cols] > 0
        uv = np.stack([cols[ok], rows[ok]], axis=1).astype(np.float64)
        X = backproject(K, uv, D[rows[ok], cols[ok]])
        colors = None if img is None else img[rows[ok], cols[ok]][:, ::-1]
        rec.log(f"world/{cid}/points", rr.Points3D(X, colors=colors), static=True)
        if img is not None:
            rec.log(f"world/{cid}/image", rr.Image(np.ascontiguousarray(img[:, :, ::-1])), static=True)
    rec.flush()
    rec.disconnect()
    return path
