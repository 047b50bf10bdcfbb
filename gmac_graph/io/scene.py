"""Scene I/O: read ``gmac-scene/1`` folders, write ``gmac-calibration/1`` documents.

Every error raised here is a :class:`SceneError` whose message names the file or field at fault
and what was expected, so the command line can print it as one line.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import check_intrinsics, check_pose_matrix
from gmac_graph.measure.depth import DepthFormatError, read_depth_png, write_depth_png
from gmac_graph.measure.lens import (
    DepthSensor,
    Lens,
    LensError,
    PinholeView,
    camera_lens,
    make_view,
)

SCENE_FORMAT = "gmac-scene/1"
CALIBRATION_FORMAT = "gmac-calibration/1"

FloatArray = NDArray[np.float64]


def json_safe(o: Any) -> Any:
    """``o`` made JSON-safe: non-finite floats become null (JSON has no NaN), numpy arrays and
    scalars become lists and numbers, mapping keys become strings."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [json_safe(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_safe(o.tolist())
    if isinstance(o, np.generic):
        return json_safe(o.item())
    return o


class SceneError(ValueError):
    """Bad scene or calibration input; the message names the file or field."""


@dataclass(frozen=True)
class Camera:
    """A camera of the rig: ``K`` (3, 3) in pixels, its lens (``dist`` coefficients of the
    ``dist_model``, see :mod:`gmac_graph.measure.lens`; None: a pinhole) and, when its depth is not
    registered to colour, its depth sensor. The solve works in its :attr:`view`."""

    id: str
    width: int
    height: int
    K: FloatArray
    dist: FloatArray | None = None
    dist_model: str = "radtan"
    depth: DepthSensor | None = None

    @property
    def lens(self) -> Lens | None:
        if self.dist is None:
            return None
        return Lens(self.dist_model, tuple(float(v) for v in self.dist))

    @property
    def view(self) -> PinholeView:
        """The pinhole view the solve uses (the identity for a pinhole with registered depth)."""
        return make_view(self.K, self.width, self.height, self.lens, self.depth)

    @property
    def depth_size(self) -> tuple[int, int]:
        """(width, height) of the camera's depth images."""
        return (self.depth.width, self.depth.height) if self.depth is not None else (self.width, self.height)


@dataclass
class Frame:
    """One synchronized capture: per camera a BGR uint8 image (H, W, 3) and a depth map in metres
    (H, W), 0 where unmeasured. ``depths`` may lack cameras without depth."""

    t: float
    images: dict[str, NDArray[np.uint8]]
    depths: dict[str, FloatArray]


@dataclass
class Scene:
    reference: str
    depth_scale: float
    cameras: list[Camera]
    frames: list[Frame]
    priors: dict[str, FloatArray] | None = None
    ground_truth: dict[str, FloatArray] | None = None
    root: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def camera_ids(self) -> list[str]:
        return [c.id for c in self.cameras]

    def camera(self, cam_id: str) -> Camera:
        for c in self.cameras:
            if c.id == cam_id:
                return c
        raise KeyError(cam_id)


def _field(obj: dict[str, Any], key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise SceneError(f"{where}: missing required field '{key}'")
    return obj[key]


def _read_image(path: Path, where: str) -> NDArray[np.uint8]:
    if not path.is_file():
        raise SceneError(f"{where}: file not found: {path} (expected a PNG or JPEG colour image)")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SceneError(f"{where}: could not decode {path} (expected a PNG or JPEG colour image)")
    out: NDArray[np.uint8] = np.asarray(img, dtype=np.uint8)
    return out


def _pose_dict(obj: Any, where: str, cam_ids: set[str]) -> dict[str, FloatArray]:
    if not isinstance(obj, dict):
        raise SceneError(f"{where}: expected an object mapping camera ids to 4x4 matrices")
    out: dict[str, FloatArray] = {}
    for cam_id, T in obj.items():
        if cam_id not in cam_ids:
            raise SceneError(f"{where}.{cam_id}: unknown camera id (cameras are {sorted(cam_ids)})")
        try:
            out[cam_id] = check_pose_matrix(T, f"{where}.{cam_id}")
        except ValueError as exc:
            raise SceneError(str(exc)) from exc
    return out


def _camera_lens(
    c: dict[str, Any], where: str, cid: str, K: FloatArray, width: int, height: int
) -> tuple[Lens | None, DepthSensor | None]:
    try:
        return camera_lens(c, where, cid, K, width, height)
    except LensError as exc:
        raise SceneError(str(exc)) from exc


def camera_json(c: Camera) -> dict[str, Any]:
    """A camera entry of ``gmac-scene/1`` (the lens and depth sensor only where present)."""
    out: dict[str, Any] = {"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()}
    if c.dist is not None:
        out["dist"] = c.dist.tolist()
        out["dist_model"] = c.dist_model
    if c.depth is not None:
        s = c.depth
        out["depth"] = {
            "width": s.width,
            "height": s.height,
            "K": s.K.tolist(),
            "T_color_depth": s.T_color_depth.tolist(),
        }
        if s.lens is not None:
            out["depth"]["dist"] = list(s.lens.coeffs)
            out["depth"]["dist_model"] = s.lens.model
    return out


def load_scene(scene_dir: Path | str, load_images: bool = True) -> Scene:
    """Read and validate ``SCENE_DIR/scene.json`` with its images and depth maps."""
    root = Path(scene_dir)
    path = root / "scene.json" if root.is_dir() else root
    root = path.parent
    if not path.is_file():
        raise SceneError(f"{path}: file not found (expected a gmac-scene/1 scene.json)")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise SceneError(f"{path}: expected a JSON object")
    fmt = doc.get("format")
    if fmt != SCENE_FORMAT:
        raise SceneError(f"{path}: format: expected '{SCENE_FORMAT}', got {fmt!r}")
    cams_doc = _field(doc, "cameras", str(path))
    if not isinstance(cams_doc, list):
        raise SceneError(f"{path}: cameras: expected a list of cameras")
    if len(cams_doc) < 2:
        raise SceneError(f"{path}: cameras: expected at least 2 cameras for a rig, got {len(cams_doc)}")
    cameras: list[Camera] = []
    seen: set[str] = set()
    for n, c in enumerate(cams_doc):
        where = f"cameras[{n}]"
        cid = _field(c, "id", where)
        if not isinstance(cid, str) or not cid:
            raise SceneError(f"{where}.id: expected a non-empty string")
        if cid in seen:
            raise SceneError(f"{where}.id: duplicate camera id {cid!r}")
        seen.add(cid)
        width, height = _field(c, "width", where), _field(c, "height", where)
        for name, val in (("width", width), ("height", height)):
            if not isinstance(val, int) or isinstance(val, bool) or val < 2:
                raise SceneError(f"{where}.{name}: expected a positive integer, got {val!r}")
        try:
            K = check_intrinsics(_field(c, "K", where), f"{where}.K (camera {cid})")
        except ValueError as exc:
            raise SceneError(str(exc)) from exc
        lens, sensor = _camera_lens(c, where, cid, K, width, height)
        cameras.append(
            Camera(
                id=cid,
                width=width,
                height=height,
                K=K,
                dist=None if lens is None else np.array(lens.coeffs),
                dist_model=lens.model if lens is not None else "radtan",
                depth=sensor,
            )
        )
    ids = {c.id for c in cameras}
    reference = _field(doc, "reference", str(path))
    if reference not in ids:
        raise SceneError(f"{path}: reference: unknown camera id {reference!r} (cameras are {sorted(ids)})")
    depth_scale = doc.get("depth_scale", 1000.0)
    if not isinstance(depth_scale, int | float) or not math.isfinite(depth_scale) or depth_scale <= 0:
        raise SceneError(f"{path}: depth_scale: expected a positive number, got {depth_scale!r}")
    frames_doc = _field(doc, "frames", str(path))
    if not isinstance(frames_doc, list) or not frames_doc:
        raise SceneError(f"{path}: frames: expected a non-empty list of frames")
    by_id = {c.id: c for c in cameras}
    frames: list[Frame] = []
    for n, fr in enumerate(frames_doc):
        where = f"frames[{n}]"
        images_doc = _field(fr, "images", where)
        depths_doc = fr.get("depths", {}) or {}
        if not isinstance(images_doc, dict) or not isinstance(depths_doc, dict):
            raise SceneError(f"{where}: images and depths: expected objects mapping camera ids to paths")
        for kind, mapping in (("images", images_doc), ("depths", depths_doc)):
            for cid in mapping:
                if cid not in ids:
                    raise SceneError(f"{where}.{kind}.{cid}: unknown camera id (cameras are {sorted(ids)})")
        images: dict[str, NDArray[np.uint8]] = {}
        depths: dict[str, FloatArray] = {}
        for cid, rel in images_doc.items():
            cam = by_id[cid]
            if load_images:
                img = _read_image(root / str(rel), f"{where}.images.{cid}")
                if img.shape[:2] != (cam.height, cam.width):
                    raise SceneError(
                        f"{where}.images.{cid}: {root / str(rel)} is {img.shape[1]}x{img.shape[0]}, "
                        f"expected {cam.width}x{cam.height} as declared for camera {cid}"
                    )
                images[cid] = img
        for cid, rel in depths_doc.items():
            cam = by_id[cid]
            try:
                d = read_depth_png(root / str(rel), float(depth_scale))
            except DepthFormatError as exc:
                raise SceneError(f"{where}.depths.{cid}: {exc}") from exc
            dw, dh = cam.depth_size
            if d.shape != (dh, dw):
                what = "depth camera" if cam.depth is not None else "image"
                raise SceneError(
                    f"{where}.depths.{cid}: {root / str(rel)} is {d.shape[1]}x{d.shape[0]}, expected "
                    f"{dw}x{dh} (the size of camera {cid}'s {what})"
                )
            depths[cid] = d
        t = fr.get("t", float(n))
        if not isinstance(t, int | float):
            raise SceneError(f"{where}.t: expected a number, got {t!r}")
        frames.append(Frame(t=float(t), images=images, depths=depths))
    priors = _pose_dict(doc["priors"], "priors", ids) if doc.get("priors") is not None else None
    gt = _pose_dict(doc["ground_truth"], "ground_truth", ids) if doc.get("ground_truth") is not None else None
    extra = _motion_fields(doc, str(path), len(frames))
    return Scene(
        reference=reference,
        depth_scale=float(depth_scale),
        cameras=cameras,
        frames=frames,
        priors=priors,
        ground_truth=gt,
        root=root,
        extra=extra,
    )


RIG_MOTIONS = ("still", "moving")


def _motion_fields(doc: dict[str, Any], where: str, n_frames: int) -> dict[str, Any]:
    """The optional motion fields: ``rig_motion`` (``"still"``, the default, or ``"moving"``: the
    rig moved between frames) and ``ground_truth_rig`` (``T_world_rig`` per frame, for evaluation)."""
    out: dict[str, Any] = {}
    motion = doc.get("rig_motion")
    if motion is not None:
        if motion not in RIG_MOTIONS:
            raise SceneError(f"{where}: rig_motion: expected one of {list(RIG_MOTIONS)}, got {motion!r:.60}")
        out["rig_motion"] = motion
    path = doc.get("ground_truth_rig")
    if path is not None:
        if not isinstance(path, list) or len(path) != n_frames:
            raise SceneError(f"{where}: ground_truth_rig: expected one 4x4 matrix per frame ({n_frames})")
        try:
            out["ground_truth_rig"] = [
                check_pose_matrix(T, f"ground_truth_rig[{n}]").tolist() for n, T in enumerate(path)
            ]
        except ValueError as exc:
            raise SceneError(f"{where}: {exc}") from exc
    return out


def write_scene(scene: Scene, scene_dir: Path | str, image_ext: str = "png") -> Path:
    """Write a scene as ``gmac-scene/1``: ``color/`` and ``depth/`` files plus ``scene.json``."""
    root = Path(scene_dir)
    root.mkdir(parents=True, exist_ok=True)
    frames_doc = []
    for n, fr in enumerate(scene.frames):
        images, depths = {}, {}
        for cid, img in fr.images.items():
            rel = f"color/{n:03d}_{cid}.{image_ext}"
            (root / "color").mkdir(exist_ok=True)
            if not cv2.imwrite(str(root / rel), img):
                raise OSError(f"{root / rel}: could not write image")
            images[cid] = rel
        for cid, d in fr.depths.items():
            rel = f"depth/{n:03d}_{cid}.png"
            write_depth_png(root / rel, d, scene.depth_scale)
            depths[cid] = rel
        frames_doc.append({"t": fr.t, "images": images, "depths": depths})
    doc: dict[str, Any] = {
        "format": SCENE_FORMAT,
        **scene.extra,
        "reference": scene.reference,
        "depth_scale": scene.depth_scale,
        "cameras": [camera_json(c) for c in scene.cameras],
        "frames": frames_doc,
    }
    if scene.ground_truth is not None:
        doc["ground_truth"] = {k: v.tolist() for k, v in scene.ground_truth.items()}
    if scene.priors is not None:
        doc["priors"] = {k: v.tolist() for k, v in scene.priors.items()}
    path = root / "scene.json"
    path.write_text(json.dumps(doc, indent=1))
    return path


@dataclass
class CameraEstimate:
    T_ref_cam: FloatArray
    sigma_rot_deg: float
    sigma_trans_m: float
    cov: FloatArray  # (6, 6), [rotation, translation]
    # the depth sensor's model, measured = gain * true + offset (None: not estimated)
    depth_gain: float | None = None
    depth_offset_m: float | None = None
    sigma_depth_gain: float | None = None
    sigma_depth_offset_m: float | None = None

    def to_json(self) -> dict[str, Any]:
        """The camera's entry of a ``gmac-calibration/1`` document."""
        return {
            "T_ref_cam": self.T_ref_cam.tolist(),
            "sigma_rot_deg": self.sigma_rot_deg,
            "sigma_trans_m": self.sigma_trans_m,
            "cov": self.cov.tolist(),
            **self.depth_json(),
        }

    def depth_json(self) -> dict[str, Any]:
        """The depth-gain fields of the camera's calibration entry (none when not estimated)."""
        if self.depth_gain is None:
            return {}
        return {
            "depth_gain": self.depth_gain,
            "depth_offset_m": self.depth_offset_m,
            "sigma_depth_gain": self.sigma_depth_gain,
            "sigma_depth_offset_m": self.sigma_depth_offset_m,
        }


@dataclass
class Calibration:
    reference: str
    cameras: dict[str, CameraEstimate]
    prior_source: str
    stats: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {
            "format": CALIBRATION_FORMAT,
            "reference": self.reference,
            "cameras": {cid: est.to_json() for cid, est in self.cameras.items()},
            "prior_source": self.prior_source,
            "stats": self.stats,
        }

    def poses(self) -> dict[str, FloatArray]:
        return {cid: est.T_ref_cam for cid, est in self.cameras.items()}


def _number(val: Any, where: str) -> float:
    """A sigma from JSON; null (how non-finite values are written) reads as NaN."""
    if val is None:
        return float("nan")
    try:
        return float(val)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{where}: expected a number, got {val!r:.60}") from exc


def calibration_from_json(doc: Any, where: str = "calibration") -> Calibration:
    """Parse and validate a ``gmac-calibration/1`` document."""
    if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
        raise SceneError(f"{where}: format: expected '{CALIBRATION_FORMAT}'")
    cams = _field(doc, "cameras", where)
    if not isinstance(cams, dict) or not cams:
        raise SceneError(f"{where}: cameras: expected a non-empty object")
    out: dict[str, CameraEstimate] = {}
    for cid, c in cams.items():
        w = f"{where}: cameras.{cid}"
        try:
            T = check_pose_matrix(_field(c, "T_ref_cam", w), f"{w}.T_ref_cam")
        except ValueError as exc:
            raise SceneError(str(exc)) from exc
        try:
            cov = np.asarray(c.get("cov", np.zeros((6, 6))), dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise SceneError(f"{w}.cov: expected a 6x6 numeric matrix") from exc
        if cov.shape != (6, 6):
            raise SceneError(f"{w}.cov: expected a 6x6 matrix, got shape {cov.shape}")
        depth = {
            k: _number(c[k], f"{w}.{k}") if c.get(k) is not None else None
            for k in ("depth_gain", "depth_offset_m", "sigma_depth_gain", "sigma_depth_offset_m")
        }
        out[cid] = CameraEstimate(
            T_ref_cam=T,
            sigma_rot_deg=_number(c.get("sigma_rot_deg", 0.0), f"{w}.sigma_rot_deg"),
            sigma_trans_m=_number(c.get("sigma_trans_m", 0.0), f"{w}.sigma_trans_m"),
            cov=cov,
            **depth,
        )
    stats = doc.get("stats", {})
    if not isinstance(stats, dict):
        raise SceneError(f"{where}: stats: expected an object")
    return Calibration(
        reference=str(_field(doc, "reference", where)),
        cameras=out,
        prior_source=str(doc.get("prior_source", "")),
        stats=dict(stats),
    )


def read_calibration(path: Path | str) -> Calibration:
    p = Path(path)
    if not p.is_file():
        raise SceneError(f"{p}: file not found (expected a gmac-calibration/1 JSON file)")
    try:
        doc = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"{p}: not valid JSON ({exc})") from exc
    return calibration_from_json(doc, str(p))
