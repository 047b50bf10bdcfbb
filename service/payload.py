"""Validation and decoding of what clients send: rig definitions and frame batches.

Everything here raises :class:`InputError` with a message that names the field and what was
expected; nothing here touches state. The worker decodes stored payloads with the same functions.
"""

from __future__ import annotations

import io
import json
import math
import re
import zlib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import check_intrinsics, check_pose_matrix
from gmac_graph.io.scene import Camera, camera_json
from gmac_graph.measure.lens import DepthSensor, Lens, LensError, PinholeView, camera_lens, make_view
from gmac_graph.rig import RigBatch, rig_batch
from service.models import RigCreate

FloatArray = NDArray[np.float64]
CAMERA_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}")
META_KEYS = {"t", "depth_scale", "priors", "idempotency_key"}
DEPTH_SCALE_MIN, DEPTH_SCALE_MAX = 1e-3, 1e9  # units per metre: from km steps to nanometres
NPY_MAGIC = b"\x93NUMPY"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"


class InputError(Exception):
    """Bad input: ``status`` (400 malformed, 413 too large, 422 invalid) and a message."""

    def __init__(self, message: str, status: int = 422) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class CameraSpec:
    """A camera of a rig: its colour image's size and ``K``, its lens and, where depth is not
    registered to colour, its depth sensor (:mod:`gmac_graph.measure.lens`)."""

    id: str
    width: int
    height: int
    K: FloatArray
    lens: Lens | None = None
    depth: DepthSensor | None = None

    @property
    def depth_size(self) -> tuple[int, int]:
        return (self.depth.width, self.depth.height) if self.depth is not None else (self.width, self.height)

    @property
    def view(self) -> PinholeView:
        """The pinhole view the engine works in (lens undone, depth registered)."""
        return make_view(self.K, self.width, self.height, self.lens, self.depth)


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{where}: expected a finite number, got {value!r:.40}")
    try:
        number = float(value)
    except OverflowError:  # a JSON integer beyond the float range
        number = math.inf
    if not math.isfinite(number):
        raise InputError(f"{where}: expected a finite number, got {value!r:.40}")
    return number


def check_rig(body: RigCreate, max_cameras: int, max_pixels: int) -> dict[str, Any]:
    """A rig definition (see API.md) checked and normalized; returns the stored config. The model
    has checked the shape (fields, types, the prior's kind); this checks what it cannot: counts,
    ids, sizes, intrinsics and the reference."""
    cams = body.cameras
    if len(cams) < 2:
        raise InputError(f"cameras: expected at least 2 cameras, got {len(cams)}")
    if len(cams) > max_cameras:
        raise InputError(f"cameras: expected at most {max_cameras} cameras, got {len(cams)}")
    out = []
    seen: set[str] = set()
    for k, cam in enumerate(cams):
        where = f"cameras[{k}]"
        if not CAMERA_ID.fullmatch(cam.id):
            raise InputError(f"{where}.id: expected 1-64 characters of A-Z a-z 0-9 _ . -, got {cam.id!r:.40}")
        if cam.id in seen:
            raise InputError(f"{where}.id: duplicate camera id {cam.id!r}")
        seen.add(cam.id)
        for key, v in (("width", cam.width), ("height", cam.height)):
            if v < 16:
                raise InputError(f"{where}.{key}: expected an integer of at least 16 pixels, got {v!r:.40}")
        if cam.width * cam.height > max_pixels:
            raise InputError(
                f"{where}: {cam.width}x{cam.height} exceeds the limit of {max_pixels} pixels per image"
            )
        K = check_K(cam.K, f"{where}.K", cam.width, cam.height)
        lens_fields = {"dist": cam.dist, "dist_model": cam.dist_model, "depth": cam.depth}
        try:  # the lens and an unregistered depth sensor (gmac-scene/1's optional camera fields)
            lens, sensor = camera_lens(lens_fields, where, cam.id, K, cam.width, cam.height)
        except LensError as exc:
            raise InputError(str(exc)) from exc
        if sensor is not None and sensor.width * sensor.height > max_pixels:
            raise InputError(
                f"{where}.depth: {sensor.width}x{sensor.height} exceeds the limit of {max_pixels} pixels"
            )
        camera = Camera(
            cam.id,
            cam.width,
            cam.height,
            K,
            dist=None if lens is None else np.array(lens.coeffs, dtype=np.float64),
            dist_model="radtan" if lens is None else lens.model,
            depth=sensor,
        )
        out.append(camera_json(camera))  # the entry as gmac-scene/1 writes it
    if body.reference not in seen:
        raise InputError(
            f"reference: expected one of the camera ids {sorted(seen)}, got {body.reference!r:.40}"
        )
    if body.name is not None and len(body.name) > 200:
        raise InputError("name: expected a string of at most 200 characters")
    return {"cameras": out, "reference": body.reference, "prior": body.prior, "name": body.name}


def check_K(value: Any, where: str, width: int, height: int) -> FloatArray:
    """The library's pinhole check, plus what a rig definition needs beyond it: positive focal
    lengths, no [1, 0] term, and a principal point near the image."""
    try:
        K = check_intrinsics(value, where)
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"{where}: singular, expected positive focal lengths fx, fy")
    if abs(K[1, 0]) > 1e-9:
        raise InputError(f"{where}: expected a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if not (-width <= K[0, 2] <= 2 * width and -height <= K[1, 2] <= 2 * height):
        raise InputError(
            f"{where}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) far outside the {width}x{height} image"
        )
    return K


def cameras_of(config: dict[str, Any]) -> list[CameraSpec]:
    out = []
    for n, c in enumerate(config["cameras"]):
        K = np.asarray(c["K"], dtype=np.float64)
        lens, sensor = camera_lens(c, f"cameras[{n}]", c["id"], K, c["width"], c["height"])
        out.append(CameraSpec(id=c["id"], width=c["width"], height=c["height"], K=K, lens=lens, depth=sensor))
    return out


def parse_meta(text: str | None, config: dict[str, Any], first_batch: bool) -> dict[str, Any]:
    """The batch's ``meta`` field: t, depth scales, priors, idempotency key."""
    if text is None:
        raise InputError("meta: required (a JSON object with at least 't')")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"meta: not valid JSON ({exc.msg} at character {exc.pos})") from exc
    except ValueError as exc:  # an integer of more than 4300 digits
        raise InputError(f"meta: not valid JSON ({str(exc).split(';')[0]})") from exc
    except RecursionError as exc:
        raise InputError("meta: not valid JSON (nested too deeply)") from exc
    if not isinstance(meta, dict):
        raise InputError("meta: expected a JSON object")
    extra = sorted(set(meta) - META_KEYS)
    if extra:
        raise InputError(f"meta.{extra[0]}: unexpected field (expected {', '.join(sorted(META_KEYS))})")
    ids = [c["id"] for c in config["cameras"]]
    out: dict[str, Any] = {"t": _number(meta.get("t"), "meta.t")}
    scales = meta.get("depth_scale", {})
    if not isinstance(scales, dict):
        raise InputError("meta.depth_scale: expected an object {camera id: units per metre}")
    for cid, v in scales.items():
        if cid not in ids:
            raise InputError(f"meta.depth_scale.{cid}: unknown camera id")
        if not DEPTH_SCALE_MIN <= _number(v, f"meta.depth_scale.{cid}") <= DEPTH_SCALE_MAX:
            raise InputError(
                f"meta.depth_scale.{cid}: expected a positive number of {DEPTH_SCALE_MIN:g} to "
                f"{DEPTH_SCALE_MAX:g} units per metre, got {v!r}"
            )
    out["depth_scale"] = {cid: float(v) for cid, v in scales.items()}
    priors = meta.get("priors")
    if priors is not None:
        if not isinstance(priors, dict):
            raise InputError("meta.priors: expected an object {camera id: 4x4 T_ref_cam}")
        checked = {}
        for cid, T in priors.items():
            if cid not in ids:
                raise InputError(f"meta.priors.{cid}: unknown camera id")
            try:
                checked[cid] = check_pose_matrix(T, f"meta.priors.{cid}").tolist()
            except (ValueError, TypeError, OverflowError) as exc:
                if isinstance(exc, OverflowError):  # a JSON integer beyond the float range
                    raise InputError(f"meta.priors.{cid}: expected finite numbers") from exc
                raise InputError(str(exc)) from exc
        missing = [c for c in ids if c not in checked and c != config["reference"]]
        if missing:
            raise InputError(
                f"meta.priors: no prior for camera(s) {', '.join(missing)} (expected one per camera)"
            )
        out["priors"] = checked
    elif first_batch and config["prior"] == "scene":
        raise InputError("meta.priors: required on the first batch of a rig whose prior is 'scene'")
    key = meta.get("idempotency_key")
    if key is not None and (not isinstance(key, str) or not 1 <= len(key) <= 128):
        raise InputError("meta.idempotency_key: expected a string of 1-128 characters")
    out["idempotency_key"] = key
    return out


PNG_COLOUR_TYPES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> channels


def png_header(data: bytes, where: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, channels) of a PNG, after checking its chunk structure and every
    chunk's CRC up to IEND (catches truncated and corrupted files without decoding pixels)."""
    if not data.startswith(PNG_MAGIC):
        raise InputError(f"{where}: expected a PNG")
    pos = len(PNG_MAGIC)
    header: tuple[int, int, int, int] | None = None
    while pos + 12 <= len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > len(data):
            raise InputError(f"{where}: truncated PNG (the {kind.decode(errors='replace')} chunk is cut off)")
        if zlib.crc32(data[pos + 4 : pos + 8 + length]) != int.from_bytes(data[end - 4 : end], "big"):
            raise InputError(f"{where}: corrupt PNG (bad CRC in its {kind.decode(errors='replace')} chunk)")
        if kind == b"IHDR":
            if length != 13:
                raise InputError(f"{where}: corrupt PNG (IHDR)")
            body = data[pos + 8 : pos + 8 + 13]
            colour = body[9]
            if colour not in PNG_COLOUR_TYPES:
                raise InputError(f"{where}: corrupt PNG (colour type {colour})")
            header = (
                int.from_bytes(body[0:4], "big"),
                int.from_bytes(body[4:8], "big"),
                body[8],
                PNG_COLOUR_TYPES[colour],
            )
        elif kind == b"IEND":
            if header is None:
                raise InputError(f"{where}: corrupt PNG (no IHDR)")
            return header
        pos = end
    raise InputError(f"{where}: truncated PNG (no IEND chunk)")


def jpeg_size(data: bytes, where: str) -> tuple[int, int]:
    """(width, height) from a JPEG's SOF marker, after checking that it ends properly."""
    if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise InputError(f"{where}: truncated JPEG (no end-of-image marker)")
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise InputError(f"{where}: corrupt JPEG (no marker at byte {pos})")
        marker = data[pos + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        seg = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if pos + 9 > len(data):
                break
            height = int.from_bytes(data[pos + 5 : pos + 7], "big")
            width = int.from_bytes(data[pos + 7 : pos + 9], "big")
            return width, height
        pos += 2 + seg
    raise InputError(f"{where}: corrupt JPEG (no frame header)")


def check_image(data: bytes, where: str, cam: CameraSpec) -> None:
    """Accept a PNG or JPEG of the camera's size: its structure (chunk CRCs, markers) and size
    checked, then every pixel decoded by the worker's own decoder, so that what is acknowledged can
    be applied (a PNG with valid CRCs but garbage pixel data is refused here)."""
    if data.startswith(PNG_MAGIC):
        w, h, depth, _channels = png_header(data, where)
        if depth not in (8, 16):
            raise InputError(f"{where}: expected an 8- or 16-bit PNG, got {depth}-bit")
    elif data.startswith(JPEG_MAGIC):
        w, h = jpeg_size(data, where)
    else:
        raise InputError(f"{where}: expected a PNG or JPEG image")
    if (w, h) != (cam.width, cam.height):
        raise InputError(f"{where}: expected {cam.width}x{cam.height} for camera {cam.id}, got {w}x{h}")
    decode_image(data, where, cam)


def check_depth(data: bytes, where: str, cam: CameraSpec, scale: float) -> None:
    """Accept a 16-bit single-channel PNG (structure checked, then decoded) or a float .npy
    (values checked), with the worker's own decoder."""
    if data.startswith(PNG_MAGIC):
        w, h, depth, channels = png_header(data, where)
        if depth != 16 or channels != 1:
            raise InputError(
                f"{where}: expected a 16-bit single-channel PNG, got {depth}-bit with {channels} channel(s)"
            )
        if (w, h) != cam.depth_size:
            dw, dh = cam.depth_size
            raise InputError(f"{where}: expected {dw}x{dh} for camera {cam.id}, got {w}x{h}")
    decode_depth(data, where, cam, scale)


def decode_image(data: bytes, where: str, cam: CameraSpec) -> NDArray[np.uint8]:
    if not (data.startswith(PNG_MAGIC) or data.startswith(JPEG_MAGIC)):
        raise InputError(f"{where}: expected a PNG or JPEG image")
    decoded = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if decoded is None:
        raise InputError(f"{where}: could not decode the image (truncated or corrupt)")
    if data.startswith(JPEG_MAGIC) and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise InputError(f"{where}: truncated JPEG (no end-of-image marker)")
    img: NDArray[np.uint8] = np.asarray(decoded, dtype=np.uint8)
    if (img.shape[1], img.shape[0]) != (cam.width, cam.height):
        got = f"{img.shape[1]}x{img.shape[0]}"
        raise InputError(f"{where}: expected {cam.width}x{cam.height} for camera {cam.id}, got {got}")
    return img


def decode_depth(data: bytes, where: str, cam: CameraSpec, scale: float) -> FloatArray:
    """A depth map in metres from a 16-bit PNG (``scale`` units per metre) or a float ``.npy``."""
    if data.startswith(NPY_MAGIC):
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError, MemoryError) as exc:  # MemoryError: a header's huge shape
            raise InputError(f"{where}: could not read the .npy array ({exc})") from exc
        if arr.dtype not in (np.float32, np.float64) or arr.ndim != 2:
            raise InputError(
                f"{where}: expected a float32 (H, W) array in metres, got {arr.dtype} {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{where}: expected finite depths (0 for no depth), got NaN or inf")
        if np.any(arr < 0):
            raise InputError(f"{where}: expected non-negative depths in metres")
        depth = arr.astype(np.float64)
    elif data.startswith(PNG_MAGIC):
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{where}: could not decode the PNG (truncated or corrupt)")
        if img.dtype != np.uint16 or img.ndim != 2:
            raise InputError(
                f"{where}: expected a 16-bit single-channel PNG, got {img.dtype} with "
                f"{1 if img.ndim == 2 else img.shape[2]} channel(s)"
            )
        depth = img.astype(np.float64) / scale
    else:
        raise InputError(f"{where}: expected a 16-bit PNG or a float32 .npy array")
    if (depth.shape[1], depth.shape[0]) != cam.depth_size:
        got = f"{depth.shape[1]}x{depth.shape[0]}"
        dw, dh = cam.depth_size
        raise InputError(f"{where}: expected {dw}x{dh} for camera {cam.id}, got {got}")
    return depth


def image_name(cid: str, data: bytes) -> str:
    return f"image.{cid}.{'png' if data.startswith(PNG_MAGIC) else 'jpg'}"


def depth_name(cid: str, data: bytes) -> str:
    return f"depth.{cid}.{'npy' if data.startswith(NPY_MAGIC) else 'png'}"


def check_files(files: dict[str, bytes], config: dict[str, Any], meta: dict[str, Any]) -> dict[str, bytes]:
    """Every upload decoded once to check it (as the worker will decode it); returns the files to
    store, by stored name."""
    cams = {c.id: c for c in cameras_of(config)}
    stored: dict[str, bytes] = {}
    for field in files:
        kind, _, cid = field.partition(".")
        if kind not in ("image", "depth") or not cid:
            raise InputError(
                f"{field}: unexpected field (expected meta, image.<camera id>, depth.<camera id>)"
            )
        if cid not in cams:
            raise InputError(f"{field}: unknown camera id {cid!r} (the rig has {', '.join(cams)})")
    missing = [cid for cid in cams if f"image.{cid}" not in files]
    if missing:
        raise InputError(f"image.{missing[0]}: missing (every camera of the rig needs an image)")
    # checks run in threads (the decodes and the .npy value checks release the GIL)
    checks: list[tuple[Callable[..., Any], tuple[Any, ...]]] = []
    for cid, cam in cams.items():
        checks.append((check_image, (files[f"image.{cid}"], f"image.{cid}", cam)))
        if f"depth.{cid}" in files:
            scale = meta["depth_scale"].get(cid, 1000.0)
            checks.append((check_depth, (files[f"depth.{cid}"], f"depth.{cid}", cam, scale)))
    with ThreadPoolExecutor(max_workers=min(4, len(checks))) as pool:
        futures = [pool.submit(fn, *fn_args) for fn, fn_args in checks]
    for fut in futures:
        fut.result()  # the first failure, in camera order
    for cid in cams:
        data = files[f"image.{cid}"]
        stored[image_name(cid, data)] = data
        if f"depth.{cid}" in files:
            stored[depth_name(cid, files[f"depth.{cid}"])] = files[f"depth.{cid}"]
    return stored


def load_batch(payload: dict[str, bytes], config: dict[str, Any], meta: dict[str, Any]) -> RigBatch:
    """A stored batch's payload (stored name -> bytes) decoded into a :class:`RigBatch`."""
    cams = cameras_of(config)
    images: list[NDArray[np.uint8] | None] = []
    depths: list[FloatArray | None] = []
    for cam in cams:
        view = cam.view  # each camera resampled into its pinhole view (lens undone, depth registered)
        name = next(n for n in (f"image.{cam.id}.png", f"image.{cam.id}.jpg") if n in payload)
        images.append(view.image(decode_image(payload[name], name, cam)))
        dnames = [n for n in (f"depth.{cam.id}.npy", f"depth.{cam.id}.png") if n in payload]
        scale = meta["depth_scale"].get(cam.id, 1000.0)
        depths.append(view.depth(decode_depth(payload[dnames[0]], dnames[0], cam, scale)) if dnames else None)
    ids = [c.id for c in cams]
    return rig_batch(ids, [c.view.K for c in cams], ids.index(config["reference"]), depths, images)
