"""Checking and encoding a batch upload (``POST /rigs/{rig_id}/batches``) without any network.

:func:`encode_batch` turns per-camera images (RGB or BGR ``uint8`` arrays, or already encoded
PNG/JPEG bytes), depth maps (float metres, or 16-bit PNG / ``.npy`` bytes) and prior poses into the
multipart ``meta`` object and the list of files that :class:`gmac_client.Client` sends. Every
argument is checked first; a bad one raises :class:`GmacArgumentError` naming it.
"""

from __future__ import annotations

import io
import math
import numbers
import uuid
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from gmac_client.errors import GmacArgumentError
from gmac_client.models import RigCamera

ColorOrder = Literal["rgb", "bgr"]
#: One multipart file: ``(field name, (file name, content, content type))``.
FileField = tuple[str, tuple[str, bytes, str]]
#: A camera of the rig as :class:`RigCamera` or a mapping with ``id``, ``width`` and ``height``.
CameraLike = RigCamera | Mapping[str, Any]

POSE_TOL = 1e-5
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_NPY_MAGIC = b"\x93NUMPY"
# JPEG start-of-frame markers (those carrying the image size).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD9)}


@dataclass
class PreparedBatch:
    """A batch whose arguments passed the checks that need no knowledge of the rig.

    Arrays are normalized (depths float32, priors float64 4x4); ``image_sizes`` / ``depth_sizes``
    hold every value's ``(width, height)``, read from the array or from the encoded bytes' header.
    """

    t: float
    color_order: ColorOrder
    images: dict[str, NDArray[np.uint8] | bytes]
    image_sizes: dict[str, tuple[int, int]]
    depths: dict[str, NDArray[np.float32] | bytes] = field(default_factory=dict)
    depth_sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    priors: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    depth_scale: dict[str, float] | None = None


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {value.shape}"
    return f"{type(value).__name__} {value!r:.60}"


def check_t(t: Any) -> float:
    """``t`` as a float, or :class:`GmacArgumentError` unless it is a finite real number."""
    if isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(float(t)):
        raise GmacArgumentError(f"t: expected a finite number (seconds), got {_describe(t)}")
    return float(t)


def _png_header(data: bytes) -> tuple[int, int, int, int] | None:
    """``(width, height, bit depth, colour type)`` of PNG bytes, or None if not a PNG."""
    if len(data) < 33 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        return None
    width = int.from_bytes(data[16:20], "big")
    height = int.from_bytes(data[20:24], "big")
    return width, height, data[24], data[25]


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` of JPEG bytes from their start-of-frame segment, or None."""
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    i = 2
    while i + 3 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_STANDALONE:
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                return None
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        if length < 2:
            return None
        i += 2 + length
    return None


def _prepare_image(name: str, value: Any) -> tuple[NDArray[np.uint8] | bytes, tuple[int, int]]:
    if isinstance(value, bytes | bytearray | memoryview):
        data = bytes(value)
        png = _png_header(data)
        if png is not None:
            return data, (png[0], png[1])
        jpeg = _jpeg_size(data)
        if jpeg is not None:
            return data, jpeg
        raise GmacArgumentError(f"{name}: expected PNG or JPEG bytes, got {len(data)} bytes of neither")
    expected = "a uint8 HxWx3 array (colour) or HxW array (gray), or PNG/JPEG bytes"
    if not isinstance(value, np.ndarray):
        raise GmacArgumentError(f"{name}: expected {expected}, got {_describe(value)}")
    if value.dtype != np.uint8:
        raise GmacArgumentError(f"{name}: expected {expected}, got dtype {value.dtype}")
    ok_shape = value.ndim == 2 or (value.ndim == 3 and value.shape[2] == 3)
    if not ok_shape or value.shape[0] < 1 or value.shape[1] < 1:
        raise GmacArgumentError(f"{name}: expected {expected}, got shape {value.shape}")
    return value, (int(value.shape[1]), int(value.shape[0]))


def _check_depth_array(name: str, value: NDArray[Any]) -> NDArray[np.float32]:
    expected = "a finite float HxW array of depths in metres (>= 0, 0 = no depth)"
    if value.dtype.kind != "f":
        hint = " (convert to float metres, or pass 16-bit PNG bytes)" if value.dtype.kind in "ui" else ""
        raise GmacArgumentError(f"{name}: expected {expected}, got dtype {value.dtype}{hint}")
    if value.ndim != 2 or value.shape[0] < 1 or value.shape[1] < 1:
        raise GmacArgumentError(f"{name}: expected {expected}, got shape {value.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        d32 = np.ascontiguousarray(value, dtype=np.float32)
    if not np.all(np.isfinite(d32)):
        raise GmacArgumentError(f"{name}: expected {expected}, got NaN or infinity (or beyond float32)")
    if d32.size and float(d32.min()) < 0.0:
        raise GmacArgumentError(f"{name}: expected {expected}, got a negative depth {float(d32.min())}")
    return d32


def _prepare_depth(name: str, value: Any) -> tuple[NDArray[np.float32] | bytes, tuple[int, int]]:
    if isinstance(value, bytes | bytearray | memoryview):
        data = bytes(value)
        png = _png_header(data)
        if png is not None:
            width, height, bit_depth, colour_type = png
            if bit_depth != 16 or colour_type != 0:
                raise GmacArgumentError(
                    f"{name}: expected a 16-bit single-channel PNG, got bit depth {bit_depth}, "
                    f"colour type {colour_type}"
                )
            return data, (width, height)
        if data.startswith(_NPY_MAGIC):
            try:
                arr = np.load(io.BytesIO(data), allow_pickle=False)
            except (ValueError, OSError, EOFError) as exc:
                raise GmacArgumentError(f"{name}: could not read the .npy bytes ({exc})") from exc
            if arr.dtype != np.float32:
                raise GmacArgumentError(f"{name}: expected a float32 .npy array, got dtype {arr.dtype}")
            d32 = _check_depth_array(name, arr)
            return data, (int(d32.shape[1]), int(d32.shape[0]))
        raise GmacArgumentError(f"{name}: expected 16-bit PNG or .npy float32 bytes, got neither")
    if not isinstance(value, np.ndarray):
        raise GmacArgumentError(
            f"{name}: expected a finite float HxW numpy array of depths in metres, got {_describe(value)}"
        )
    d32 = _check_depth_array(name, value)
    return d32, (int(d32.shape[1]), int(d32.shape[0]))


def check_pose(name: str, value: Any, tol: float = POSE_TOL) -> NDArray[np.float64]:
    """``value`` as a float64 4x4 rigid transform, or :class:`GmacArgumentError` naming ``name``."""
    try:
        M = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GmacArgumentError(f"{name}: expected a 4x4 numeric matrix, got {_describe(value)}") from exc
    if M.shape != (4, 4):
        raise GmacArgumentError(f"{name}: expected a 4x4 matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise GmacArgumentError(f"{name}: expected a 4x4 matrix of finite numbers, got NaN or infinity")
    R = M[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or abs(float(np.linalg.det(R)) - 1.0) > tol:
        raise GmacArgumentError(
            f"{name}: expected a rigid transform, the top-left 3x3 block a rotation (R^T R = I, det R = +1)"
        )
    if np.abs(M[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        raise GmacArgumentError(f"{name}: expected the last row to be [0, 0, 0, 1], got {M[3].tolist()}")
    return M


def _mapping(name: str, value: Any, what: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise GmacArgumentError(
            f"{name}: expected a dict mapping camera ids to {what}, got {_describe(value)}"
        )
    for key in value:
        if not isinstance(key, str):
            raise GmacArgumentError(f"{name}: expected camera ids (str) as keys, got {key!r}")
    return value


def prepare_batch(
    images: Mapping[str, Any],
    depths: Mapping[str, Any] | None = None,
    t: float = 0.0,
    priors: Mapping[str, Any] | None = None,
    *,
    color_order: ColorOrder = "rgb",
    depth_scale: Mapping[str, float] | None = None,
) -> PreparedBatch:
    """Check everything that needs no knowledge of the rig; raise :class:`GmacArgumentError`."""
    t_f = check_t(t)
    if color_order not in ("rgb", "bgr"):
        raise GmacArgumentError(f"color_order: expected 'rgb' or 'bgr', got {color_order!r}")
    _mapping("images", images, "images")
    if not images:
        raise GmacArgumentError("images: expected one image per camera of the rig, got an empty dict")
    out = PreparedBatch(t=t_f, color_order=color_order, images={}, image_sizes={})
    for cid, img in images.items():
        out.images[cid], out.image_sizes[cid] = _prepare_image(f"images[{cid!r}]", img)
    if depths is not None:
        _mapping("depths", depths, "depth maps")
        for cid, d in depths.items():
            out.depths[cid], out.depth_sizes[cid] = _prepare_depth(f"depths[{cid!r}]", d)
    if priors is not None:
        _mapping("priors", priors, "4x4 T_ref_cam matrices")
        for cid, T in priors.items():
            out.priors[cid] = check_pose(f"priors[{cid!r}]", T)
    if depth_scale is not None:
        _mapping("depth_scale", depth_scale, "units per metre")
        scales: dict[str, float] = {}
        for cid, s in depth_scale.items():
            ok = isinstance(s, numbers.Real) and not isinstance(s, bool) and math.isfinite(float(s))
            if not ok or float(s) <= 0:
                raise GmacArgumentError(
                    f"depth_scale[{cid!r}]: expected a positive number (units per metre), got {_describe(s)}"
                )
            scales[cid] = float(s)
        out.depth_scale = scales
    return out


def camera_sizes(cameras: Sequence[CameraLike]) -> dict[str, tuple[int, int]]:
    """``{camera id: (width, height)}`` of the rig's cameras, in their order."""
    sizes: dict[str, tuple[int, int]] = {}
    for cam in cameras:
        if isinstance(cam, RigCamera):
            sizes[cam.id] = (cam.width, cam.height)
        else:
            sizes[str(cam["id"])] = (int(cam["width"]), int(cam["height"]))
    return sizes


def check_against_rig(batch: PreparedBatch, cameras: Sequence[CameraLike], rig_id: str | None = None) -> None:
    """Check a prepared batch against the rig's cameras: ids known, every camera present, sizes."""
    sizes = camera_sizes(cameras)
    rig = f"rig {rig_id!r}" if rig_id else "the rig"
    known = list(sizes)
    for name, ids in (
        ("images", batch.images),
        ("depths", batch.depths),
        ("priors", batch.priors),
        ("depth_scale", batch.depth_scale or {}),
    ):
        unknown = [cid for cid in ids if cid not in sizes]
        if unknown:
            raise GmacArgumentError(f"{name}: unknown camera ids {unknown} ({rig} has cameras {known})")
    missing = [cid for cid in sizes if cid not in batch.images]
    if missing:
        raise GmacArgumentError(
            f"images: missing an image for cameras {missing} (every camera of {rig} needs one: {known})"
        )
    for name, got in (("images", batch.image_sizes), ("depths", batch.depth_sizes)):
        for cid, (w, h) in got.items():
            W, H = sizes[cid]
            if (w, h) != (W, H):
                raise GmacArgumentError(
                    f"{name}[{cid!r}]: size is {w}x{h}, expected {W}x{H} (camera {cid}'s width x height)"
                )


def _image_file(cid: str, value: NDArray[np.uint8] | bytes, color_order: ColorOrder) -> FileField:
    if isinstance(value, bytes):
        is_png = value.startswith(_PNG_SIGNATURE)
        return (
            f"image.{cid}",
            (f"{cid}.{'png' if is_png else 'jpg'}", value, f"image/{'png' if is_png else 'jpeg'}"),
        )
    img: NDArray[Any] = np.asarray(value)
    if img.ndim == 3 and color_order == "bgr":
        img = img[:, :, ::-1]  # PNG stores RGB
    return (f"image.{cid}", (f"{cid}.png", encode_png(img), "image/png"))


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")


def encode_png(img: NDArray[np.uint8]) -> bytes:
    """An 8-bit PNG of a ``uint8`` (H, W) gray or (H, W, 3) RGB image: every row with the Sub filter
    (the difference to the pixel on its left), then zlib at level 1 -- about OpenCV's default size
    and speed, with no image library (the SDK needs only numpy and httpx)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    height, width = img.shape[:2]
    channels = 1 if img.ndim == 2 else int(img.shape[2])
    rows = img.reshape(height, width * channels)
    sub = rows.copy()
    sub[:, channels:] -= rows[:, :-channels]  # uint8 arithmetic wraps, as the filter wants
    raw = np.empty((height, width * channels + 1), dtype=np.uint8)
    raw[:, 0] = 1  # filter type Sub
    raw[:, 1:] = sub
    colour = 0 if channels == 1 else 2
    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, colour, 0, 0, 0])
    return b"".join(
        [_PNG_SIGNATURE, _png_chunk(b"IHDR", ihdr), _png_chunk(b"IDAT", zlib.compress(raw.tobytes(), 1)),
         _png_chunk(b"IEND", b"")]
    )  # fmt: skip


def _depth_file(cid: str, value: NDArray[np.float32] | bytes) -> FileField:
    if isinstance(value, bytes):
        if value.startswith(_PNG_SIGNATURE):
            return (f"depth.{cid}", (f"{cid}.png", value, "image/png"))
        return (f"depth.{cid}", (f"{cid}.npy", value, "application/octet-stream"))
    buf = io.BytesIO()
    np.save(buf, value, allow_pickle=False)
    return (f"depth.{cid}", (f"{cid}.npy", buf.getvalue(), "application/octet-stream"))


def encode_prepared(batch: PreparedBatch, idempotency_key: str) -> tuple[dict[str, Any], list[FileField]]:
    """The multipart ``meta`` object and files of a checked batch."""
    meta: dict[str, Any] = {"t": batch.t, "idempotency_key": idempotency_key}
    if batch.priors:
        meta["priors"] = {cid: T.tolist() for cid, T in batch.priors.items()}
    if batch.depth_scale:
        meta["depth_scale"] = dict(batch.depth_scale)
    files = [_image_file(cid, img, batch.color_order) for cid, img in batch.images.items()]
    files += [_depth_file(cid, d) for cid, d in batch.depths.items()]
    return meta, files


def new_idempotency_key() -> str:
    """A fresh idempotency key (uuid4 hex)."""
    return uuid.uuid4().hex


def encode_batch(
    cameras: Sequence[CameraLike],
    images: Mapping[str, Any],
    depths: Mapping[str, Any] | None = None,
    t: float = 0.0,
    priors: Mapping[str, Any] | None = None,
    *,
    color_order: ColorOrder = "rgb",
    depth_scale: Mapping[str, float] | None = None,
    idempotency_key: str | None = None,
    rig_id: str | None = None,
) -> tuple[dict[str, Any], list[FileField]]:
    """Check a batch against the rig's ``cameras`` and encode it for upload.

    Returns ``(meta, files)``: ``meta`` is the object sent (as a JSON string) in the multipart
    field ``meta`` (``t``, ``idempotency_key`` (a fresh one unless given), ``priors`` as nested
    lists when given, ``depth_scale`` when given); ``files`` holds ``("image.<cam_id>",
    ("<cam_id>.png", png_bytes, "image/png"))`` per camera (arrays are encoded as PNG with OpenCV,
    RGB arrays converted to BGR first so the stored colours are right; bytes are sent as they
    are) and ``("depth.<cam_id>", ("<cam_id>.npy", npy_bytes, "application/octet-stream"))`` per
    depth map (float32 metres). Raises :class:`GmacArgumentError` naming the bad argument.
    """
    batch = prepare_batch(images, depths, t, priors, color_order=color_order, depth_scale=depth_scale)
    check_against_rig(batch, cameras, rig_id)
    return encode_prepared(batch, idempotency_key or new_idempotency_key())
