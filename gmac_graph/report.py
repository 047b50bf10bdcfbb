"""An HTML report of a calibration: the rig drawn in 3-D and from above with uncertainty ellipses,
depth-disagreement histograms and a re-projection before and after (with a scene), and the
convergence of the estimate over calibration versions (with a history).

Every plot is drawn with OpenCV primitives into a PNG beside ``index.html``; the page links them
relatively, so the folder can be moved or served as it is. Conventions: poses are ``T_ref_cam``
(camera-to-reference, OpenCV camera axes, metres); a camera's 6x6 ``cov`` is GTSAM's Pose3
tangent covariance, [rotation, translation], with the translation block in the camera's own axes
(Pose3 retracts as ``T Exp(xi)``).
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.depth import DepthStack, sample_level
from gmac_graph.geometry import (
    backproject,
    check_pose_matrix,
    invert,
    project,
    relative,
    rotation_angle_deg,
    transform,
)
from gmac_graph.metrics import pose_errors
from gmac_graph.options import SolveOptions
from gmac_graph.scene import Calibration, Scene, SceneError, calibration_from_json, json_safe
from gmac_graph.solve import batch_from_scene

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]
Color = tuple[int, int, int]

MAX_RESIDUAL_M = 0.10  # disagreements beyond this are other surfaces (occlusions), not pose error
ELLIPSE_SIGMA = 2.0

# BGR, the "tab10" colours
PALETTE: tuple[Color, ...] = (
    (180, 119, 31),
    (14, 127, 255),
    (44, 160, 44),
    (40, 39, 214),
    (189, 103, 148),
    (75, 86, 140),
    (194, 119, 227),
    (127, 127, 127),
    (34, 189, 188),
    (207, 190, 23),
)
INK: Color = (40, 40, 40)
GRID: Color = (225, 225, 225)
WHITE: Color = (255, 255, 255)
BEFORE_COLOR: Color = (14, 127, 255)
AFTER_COLOR: Color = (180, 119, 31)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def camera_color(n: int) -> Color:
    return PALETTE[n % len(PALETTE)]


# --------------------------------------------------------------------------------------------
# drawing primitives


def _canvas(width: int, height: int) -> Image:
    return np.full((height, width, 3), 255, dtype=np.uint8)


def _text(
    img: Image,
    s: str,
    x: float,
    y: float,
    color: Color = INK,
    scale: float = 0.45,
    align: str = "left",
    valign: str = "baseline",
    thickness: int = 1,
) -> None:
    """``cv2.putText`` anchored left/center/right and top/middle/baseline (Hershey fonts are
    ASCII only, so labels spell 'sigma' and 'deg')."""
    (w, h), _ = cv2.getTextSize(s, FONT, scale, thickness)
    dx = {"left": 0.0, "center": -w / 2, "right": -float(w)}[align]
    dy = {"baseline": 0.0, "middle": h / 2, "top": float(h)}[valign]
    cv2.putText(img, s, (round(x + dx), round(y + dy)), FONT, scale, color, thickness, cv2.LINE_AA)


def _pts(xy: FloatArray) -> NDArray[np.int32]:
    return np.round(np.asarray(xy, dtype=np.float64)).astype(np.int32).reshape(-1, 1, 2)


def _polyline(img: Image, xy: FloatArray, color: Color, thickness: int = 1, closed: bool = False) -> None:
    if len(xy) >= 2:
        cv2.polylines(img, [_pts(xy)], closed, color, thickness, cv2.LINE_AA)


def _dashed(
    img: Image, p0: tuple[float, float], p1: tuple[float, float], color: Color, dash: float = 6
) -> None:
    a, b = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    n = max(1, int(np.linalg.norm(b - a) / dash))
    for k in range(0, n, 2):
        q0 = a + (b - a) * k / n
        q1 = a + (b - a) * min(k + 1, n) / n
        cv2.line(img, tuple(round(v) for v in q0), tuple(round(v) for v in q1), color, 1, cv2.LINE_AA)


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values (1, 2 or 5 times a power of ten apart) covering [lo, hi], about ``n``."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 5.0, 10.0) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    k = 0
    while first + k * step <= hi + 1e-9 * step:
        ticks.append(first + k * step)
        k += 1
    return ticks


def _tick_label(v: float, ticks: Sequence[float]) -> str:
    step = abs(ticks[1] - ticks[0]) if len(ticks) > 1 else abs(v) or 1.0
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    return f"{v:.{decimals}f}" if abs(v) > 1e-12 * step else "0"


def _legend(img: Image, items: Sequence[tuple[str, Color]], x_right: int, y_top: int) -> None:
    """A boxed legend whose top-right corner is at (x_right, y_top)."""
    if not items:
        return
    w = max(cv2.getTextSize(label, FONT, 0.42, 1)[0][0] for label, _ in items) + 40
    h = 18 * len(items) + 8
    x0 = x_right - w
    cv2.rectangle(img, (x0, y_top), (x_right, y_top + h), WHITE, -1)
    cv2.rectangle(img, (x0, y_top), (x_right, y_top + h), (170, 170, 170), 1)
    for n, (label, color) in enumerate(items):
        y = y_top + 14 + 18 * n
        cv2.line(img, (x0 + 6, y - 4), (x0 + 26, y - 4), color, 2, cv2.LINE_AA)
        _text(img, label, x0 + 32, y, scale=0.42)


@dataclass
class PlotAxes:
    """A data rectangle on a canvas: pixel box (left, top, right, bottom) and data limits."""

    left: int
    top: int
    right: int
    bottom: int
    xlim: tuple[float, float]
    ylim: tuple[float, float]

    def px(self, x: Any, y: Any) -> FloatArray:
        """Data (x, y) -> pixel (u, v), (N, 2); y grows upwards."""
        xs = np.atleast_1d(np.asarray(x, dtype=np.float64))
        ys = np.atleast_1d(np.asarray(y, dtype=np.float64))
        u = self.left + (xs - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (self.right - self.left)
        v = self.bottom - (ys - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (self.bottom - self.top)
        return np.stack([u, v], axis=-1)

    def scale(self) -> float:
        """Pixels per data unit along x."""
        return (self.right - self.left) / (self.xlim[1] - self.xlim[0])

    def equalize(self) -> None:
        """Widen one of the limits so a data unit spans the same pixels along x and y."""
        sx = (self.xlim[1] - self.xlim[0]) / (self.right - self.left)
        sy = (self.ylim[1] - self.ylim[0]) / (self.bottom - self.top)
        if sx > sy:
            c, half = sum(self.ylim) / 2, sx * (self.bottom - self.top) / 2
            self.ylim = (c - half, c + half)
        else:
            c, half = sum(self.xlim) / 2, sy * (self.right - self.left) / 2
            self.xlim = (c - half, c + half)

    def draw(
        self,
        img: Image,
        title: str,
        xlabel: str,
        ylabel: str,
        integer_x: bool = False,
    ) -> None:
        """Grid, frame, ticks with labels, axis labels and title."""
        xt = nice_ticks(*self.xlim, n=6)
        if integer_x:
            xt = [t for t in xt if abs(t - round(t)) < 1e-9] or [round(sum(self.xlim) / 2)]
        yt = nice_ticks(*self.ylim, n=5)
        for t in xt:
            u = self.px(t, self.ylim[0])[0, 0]
            cv2.line(img, (int(u), self.top), (int(u), self.bottom), GRID, 1)
            cv2.line(img, (int(u), self.bottom), (int(u), self.bottom + 4), INK, 1)
            _text(
                img,
                _tick_label(t, xt) if not integer_x else str(round(t)),
                u,
                self.bottom + 8,
                align="center",
                valign="top",
                scale=0.4,
            )
        for t in yt:
            v = self.px(self.xlim[0], t)[0, 1]
            cv2.line(img, (self.left, int(v)), (self.right, int(v)), GRID, 1)
            cv2.line(img, (self.left - 4, int(v)), (self.left, int(v)), INK, 1)
            _text(img, _tick_label(t, yt), self.left - 7, v, align="right", valign="middle", scale=0.4)
        cv2.rectangle(img, (self.left, self.top), (self.right, self.bottom), INK, 1)
        _text(img, xlabel, (self.left + self.right) / 2, self.bottom + 36, align="center", scale=0.45)
        # OpenCV draws no rotated text: the y label goes above the axis
        _text(img, ylabel, self.left - 4, self.top - 8, scale=0.42)
        _text(
            img, title, (self.left + self.right) / 2, self.top - 26, align="center", scale=0.55, thickness=1
        )


def _limits(values: FloatArray, pad: float = 0.08, floor: float = 1e-6) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    span = max(hi - lo, floor, abs(hi) * 1e-3)
    return lo - pad * span, hi + pad * span


def _write_png(path: Path, img: Image) -> Path:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: could not write the image")
    return path


# --------------------------------------------------------------------------------------------
# poses and uncertainty


def rig_poses(calib: Calibration) -> dict[str, FloatArray]:
    """``T_ref_cam`` per camera re-expressed in the reference camera's frame (a no-op when the
    reference pose is the identity, as the format says)."""
    if calib.reference not in calib.cameras:
        raise SceneError(
            f"calibration: reference {calib.reference!r} has no entry in cameras ({', '.join(calib.cameras)})"
        )
    T_cam0_ref = invert(calib.cameras[calib.reference].T_ref_cam)
    return {cid: T_cam0_ref @ est.T_ref_cam for cid, est in calib.cameras.items()}


@dataclass(frozen=True)
class EllipseAxes:
    """An uncertainty ellipse in a plot plane: semi-axes (m) and the major axis's direction (deg,
    counter-clockwise from the plane's first axis towards its second)."""

    major_m: float
    minor_m: float
    angle_deg: float
    axes: FloatArray  # (2, 2): columns are the unit major and minor directions


def position_covariance(cov: FloatArray, T_ref_cam: FloatArray) -> FloatArray | None:
    """(3, 3) covariance of the camera centre in reference axes, ``R Sigma_t R^T``, from a 6x6
    [rotation, translation] Pose3 covariance whose translation block is in camera axes; None when
    any entry is unknown (NaN)."""
    C = np.asarray(cov, dtype=np.float64)
    if C.shape != (6, 6) or not np.all(np.isfinite(C[3:, 3:])):
        return None
    R = T_ref_cam[:3, :3]
    S: FloatArray = R @ C[3:, 3:] @ R.T
    return (S + S.T) / 2


def ellipse_axes(
    cov: FloatArray,
    T_ref_cam: FloatArray | None = None,
    plane: tuple[int, int] = (0, 2),
    n_sigma: float = ELLIPSE_SIGMA,
) -> EllipseAxes | None:
    """The ``n_sigma`` ellipse of a camera's position projected to the plot plane spanned by the
    reference axes ``plane`` (default x-z, the view from above as y points down). ``cov`` is the
    camera's 6x6 [rot, trans] covariance; ``T_ref_cam`` rotates its translation block into
    reference axes (identity when None). The projection of a Gaussian onto a plane is its marginal
    there, so the ellipse comes from the 2x2 sub-block. None when the covariance is unknown."""
    S = position_covariance(cov, np.eye(4) if T_ref_cam is None else T_ref_cam)
    if S is None:
        return None
    a, b = plane
    S2 = S[np.ix_([a, b], [a, b])]
    w, V = np.linalg.eigh(S2)  # ascending
    w = np.clip(w, 0.0, None)
    major, minor = n_sigma * math.sqrt(w[1]), n_sigma * math.sqrt(w[0])
    axes = np.stack([V[:, 1], V[:, 0]], axis=1)
    angle = math.degrees(math.atan2(axes[1, 0], axes[0, 0]))
    return EllipseAxes(major_m=major, minor_m=minor, angle_deg=angle, axes=axes)


def plot_plane(positions: FloatArray) -> tuple[int, int]:
    """The two reference axes with the largest spread of camera centres (N, 3), preferring x, z
    and then y on ties: from above (x-z) unless the rig stands taller than it is deep or wide."""
    P = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    spread = P.max(axis=0) - P.min(axis=0) if len(P) else np.zeros(3)
    order = sorted((0, 2, 1), key=lambda k: -round(float(spread[k]), 6))
    a, b = sorted(order[:2])
    return a, b


def _exaggeration(max_major_m: float, span_m: float) -> float:
    """A 1-2-5 factor that makes the largest ellipse about 5% of the plot's span (1 when it is
    already visible)."""
    if not (max_major_m > 0 and span_m > 0):
        return 1.0
    want = 0.05 * span_m / max_major_m
    if want <= 1.0:
        return 1.0
    mag = 10.0 ** math.floor(math.log10(want))
    return max(m * mag for m in (1.0, 2.0, 5.0) if m * mag <= want)


# --------------------------------------------------------------------------------------------
# the rig plots

_AXIS_NAMES = "xyz"
_AXIS_COLORS: tuple[Color, ...] = ((40, 39, 214), (44, 160, 44), (180, 119, 31))  # x red, y green, z blue


def _frustum(T_ref_cam: FloatArray, K: FloatArray | None, width: int, height: int, size: float) -> FloatArray:
    """Apex and 4 image-corner points (5, 3) in reference axes, the corners at depth ``size``."""
    if K is None:  # a generic 60 x 45 deg camera
        corners = np.array([[-0.58, -0.41, 1.0], [0.58, -0.41, 1.0], [0.58, 0.41, 1.0], [-0.58, 0.41, 1.0]])
    else:
        uv = np.array([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])
        corners = backproject(K, uv, np.ones(4))
    pts = np.vstack([np.zeros(3), corners * size])
    out: FloatArray = transform(T_ref_cam, pts)
    return out


def _intrinsics(scene: Scene | None, cid: str) -> tuple[FloatArray | None, int, int]:
    if scene is not None and cid in scene.camera_ids:
        cam = scene.camera(cid)
        return cam.K, cam.width, cam.height
    return None, 4, 3


def _rig_size(P: FloatArray) -> float:
    """A length for frustums and axes: an eighth of the rig's extent (10 cm for a point rig)."""
    extent = float(np.max(P.max(axis=0) - P.min(axis=0))) if len(P) > 1 else 0.0
    return 0.125 * extent if extent > 1e-3 else 0.1


def draw_rig_3d(
    poses: dict[str, FloatArray],
    scene: Scene | None = None,
    azimuth_deg: float = 35.0,
    elevation_deg: float = 28.0,
    size: tuple[int, int] = (800, 600),
) -> Image:
    """An oblique orthographic view of the rig: per camera a frustum pyramid (image plane at an
    eighth of the rig's extent, a filled tab on its top edge), its id, and the reference axes. The
    viewer stands behind and above the reference camera (up = -y, OpenCV axes), turned by
    ``azimuth_deg`` about the vertical."""
    W, H = size
    img = _canvas(W, H)
    ids = list(poses)
    P = np.array([poses[c][:3, 3] for c in ids])
    s = _rig_size(P)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    to_viewer = np.array([math.sin(az) * math.cos(el), -math.sin(el), -math.cos(az) * math.cos(el)])
    forward = -to_viewer
    up_world = np.array([0.0, -1.0, 0.0])
    right = np.cross(forward, up_world)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)

    shapes: list[tuple[str, int, FloatArray]] = []
    for n, cid in enumerate(ids):
        K, w, h = _intrinsics(scene, cid)
        shapes.append((cid, n, _frustum(poses[cid], K, w, h, s)))
    axes_pts = np.vstack([np.zeros(3), np.eye(3) * 1.6 * s])
    every = np.vstack([axes_pts, *[f for _, _, f in shapes]])

    def view(X: FloatArray) -> FloatArray:
        return np.stack([X @ right, X @ up], axis=-1)

    V = view(every)
    ax = PlotAxes(40, 60, W - 40, H - 40, _limits(V[:, 0], 0.1), _limits(V[:, 1], 0.1))
    ax.equalize()

    def px(X: FloatArray) -> FloatArray:
        v = view(np.atleast_2d(X))
        return ax.px(v[:, 0], v[:, 1])

    # the reference axes
    o = px(np.zeros(3))[0]
    for k in range(3):
        e = px(axes_pts[k + 1])[0]
        cv2.arrowedLine(
            img,
            tuple(int(x) for x in o),
            tuple(int(x) for x in e),
            _AXIS_COLORS[k],
            2,
            cv2.LINE_AA,
            tipLength=0.08,
        )
        _text(img, _AXIS_NAMES[k], e[0] + 4, e[1] - 4, color=_AXIS_COLORS[k], scale=0.5)
    # farthest frustum first, so nearer ones paint over it
    shapes.sort(key=lambda t: -float(t[2][0] @ forward))
    for cid, n, F in shapes:
        color = camera_color(n)
        q = px(F)
        overlay = img.copy()
        cv2.fillPoly(overlay, [_pts(q[1:5])], color, cv2.LINE_AA)
        img[:] = cv2.addWeighted(overlay, 0.18, img, 0.82, 0)
        _polyline(img, q[1:5], color, 2, closed=True)
        for k in range(1, 5):
            _polyline(img, np.stack([q[0], q[k]]), color, 1)
        # the tab on the image's top edge (camera -y) tells up from down
        top_mid = (F[1] + F[2]) / 2
        tab = np.stack(
            [
                F[1] + (top_mid - F[1]) * 0.5,
                F[2] + (top_mid - F[2]) * 0.5,
                top_mid + (top_mid - (F[3] + F[4]) / 2) * 0.25,
            ]
        )
        cv2.fillPoly(img, [_pts(px(tab))], color, cv2.LINE_AA)
        cv2.circle(img, tuple(int(x) for x in q[0]), 3, color, -1, cv2.LINE_AA)
        _text(img, cid, q[0][0] + 6, q[0][1] - 6, color=color, scale=0.5, thickness=1)
    _text(
        img,
        "rig, oblique view (reference axes: x red, y green, z blue)",
        W / 2,
        30,
        align="center",
        scale=0.55,
    )
    return img


@dataclass(frozen=True)
class TopView:
    """What :func:`draw_rig_top` drew: the plane, the ellipse exaggeration and each ellipse."""

    plane: tuple[int, int]
    exaggeration: float
    ellipses: dict[str, EllipseAxes | None]


def draw_rig_top(
    calib: Calibration,
    ground_truth: dict[str, FloatArray] | None = None,
    size: tuple[int, int] = (800, 620),
) -> tuple[Image, TopView]:
    """The rig seen along its axis of least spread (from above, x-z, for most rigs): camera centres
    with their viewing directions, 2-sigma position ellipses (none where the covariance is unknown;
    scaled by a stated factor when they would be too small to see) and, given a ground truth,
    its centres as crosses."""
    W, H = size
    img = _canvas(W, H)
    poses = rig_poses(calib)
    ids = list(poses)
    P = np.array([poses[c][:3, 3] for c in ids])
    a, b = plot_plane(P)
    s = _rig_size(P)
    heads = np.array([poses[c][:3, 3] + poses[c][:3, 2] * s for c in ids])
    gt: dict[str, FloatArray] = {}
    if ground_truth and calib.reference in ground_truth:
        inv = invert(ground_truth[calib.reference])
        gt = {c: inv @ T for c, T in ground_truth.items() if c in poses}
    pts = np.vstack([P, heads, *[T[:3, 3][None] for T in gt.values()]])
    ax = PlotAxes(90, 70, W - 30, H - 60, _limits(pts[:, a], 0.12), _limits(pts[:, b], 0.12))
    ax.equalize()
    ellipses = {c: ellipse_axes(calib.cameras[c].cov, poses[c], (a, b)) for c in ids}
    majors = [e.major_m for e in ellipses.values() if e is not None]
    span = min(ax.xlim[1] - ax.xlim[0], ax.ylim[1] - ax.ylim[0])
    gain = _exaggeration(max(majors) if majors else 0.0, span)
    names = _AXIS_NAMES[a], _AXIS_NAMES[b]
    ax.draw(img, f"rig from the {names[0]}-{names[1]} plane", f"{names[0]} (m)", f"{names[1]} (m)")
    t = np.linspace(0, 2 * math.pi, 73)
    for n, cid in enumerate(ids):
        color = camera_color(n)
        c = P[n][[a, b]]
        e = ellipses[cid]
        if e is not None and e.major_m > 0:
            ring = c + gain * (e.axes @ np.stack([e.major_m * np.cos(t), e.minor_m * np.sin(t)])).T
            _polyline(img, ax.px(ring[:, 0], ring[:, 1]), color, 1, closed=True)
        if cid in gt:
            g = ax.px(*gt[cid][:3, 3][[a, b]])[0]
            cv2.drawMarker(img, (int(g[0]), int(g[1])), INK, cv2.MARKER_CROSS, 12, 1, cv2.LINE_AA)
        p0 = ax.px(*c)[0]
        p1 = ax.px(*heads[n][[a, b]])[0]
        cv2.arrowedLine(
            img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), color, 1, cv2.LINE_AA, tipLength=0.15
        )
        cv2.circle(img, (int(p0[0]), int(p0[1])), 4, color, -1, cv2.LINE_AA)
        _text(img, cid, p0[0] + 7, p0[1] + 16, color=color, scale=0.5)
    note = f"ellipses: {ELLIPSE_SIGMA:g}-sigma position"
    note += f", drawn x{gain:g}" if gain != 1 else ""
    if any(e is None for e in ellipses.values()):
        note += "; none where the covariance is unknown"
    if gt:
        note += "; + ground truth"
    _text(img, note, W / 2, H - 12, align="center", scale=0.42)
    return img, TopView(plane=(a, b), exaggeration=gain, ellipses=ellipses)


# --------------------------------------------------------------------------------------------
# depth disagreement between camera pairs


@dataclass(frozen=True)
class PairResiduals:
    """Camera ``source``'s depth moved into camera ``target``: ``residuals_m`` = |p_z - D_target|
    of the points under ``max_m``; ``compared`` = points that landed on a clean surface of the
    target (the overlap, before the cut)."""

    source: str
    target: str
    residuals_m: FloatArray
    compared: int

    @property
    def median_m(self) -> float:
        return float(np.median(self.residuals_m)) if len(self.residuals_m) else float("nan")


class RigDepth:
    """A scene's depth maps, ready to compare camera pairs: per camera its K and
    :class:`DepthStack` (cameras without depth in every frame are left out)."""

    def __init__(self, scene: Scene, cameras: Sequence[str] | None = None, grid_points: int = 20000) -> None:
        batch = batch_from_scene(scene, SolveOptions())
        keep = set(scene.camera_ids if cameras is None else cameras)
        self.ids = [
            c for c, d in zip(batch.camera_ids, batch.depths, strict=True) if d is not None and c in keep
        ]
        self.K = {c: batch.K[batch.camera_ids.index(c)] for c in self.ids}
        self.stacks: dict[str, DepthStack] = {}
        for c, d in zip(batch.camera_ids, batch.depths, strict=True):
            if d is not None and c in keep:
                self.stacks[c] = d
        self.n_frames = batch.n_frames
        self.grid_points = grid_points

    def _grid(self, cid: str, frame: int) -> tuple[FloatArray, FloatArray]:
        """Pixels (N, 2) on a grid of about ``grid_points`` over clean cells of ``cid``'s depth,
        and their depths (N,)."""
        st = self.stacks[cid]
        _, H, W = st.raw.shape
        step = max(1, round(math.sqrt(H * W / self.grid_points)))
        rows, cols = np.mgrid[0 : H - 1 : step, 0 : W - 1 : step]
        rows, cols = rows.reshape(-1), cols.reshape(-1)
        z = st.raw[frame, rows, cols]
        ok = st.cells[frame, rows, cols] & (z > 0)
        uv = np.stack([cols[ok], rows[ok]], axis=1).astype(np.float64)
        return uv, z[ok]

    def pair_residuals(
        self, T_ref_cam: dict[str, FloatArray], max_m: float = MAX_RESIDUAL_M
    ) -> list[PairResiduals]:
        """Every ordered pair (i, j) of cameras with depth and a pose in ``T_ref_cam``: camera i's
        clean pixels on a grid lifted with its depth, moved into camera j (``T_j_i``), and
        compared with j's depth where j sees a clean surface (bilinear, no depth jump)."""
        ids = [c for c in self.ids if c in T_ref_cam]
        out = []
        for i in ids:
            for j in ids:
                if i == j:
                    continue
                T_j_i = relative(T_ref_cam[i], T_ref_cam[j])
                res, compared = [], 0
                for f in range(self.n_frames):
                    uv, z = self._grid(i, f)
                    p_j = transform(T_j_i, backproject(self.K[i], uv, z))
                    in_front = p_j[:, 2] > 1e-6
                    s = sample_level(
                        self.stacks[j].level(0.0),
                        np.full(len(p_j), f, dtype=np.int64),
                        project(self.K[j], p_j),
                        want_grad=False,
                    )
                    ok = s.valid & in_front
                    d = np.abs(p_j[ok, 2] - s.value[ok])
                    compared += int(ok.sum())
                    res.append(d[d < max_m])
                out.append(PairResiduals(i, j, np.concatenate(res) if res else np.zeros(0), compared))
        return out

    def warp(
        self, source: str, target: str, T_ref_cam: dict[str, FloatArray], frame: int = 0, fill: bool = True
    ) -> FloatArray:
        """Camera ``source``'s depth re-projected into camera ``target``'s image (H_t, W_t): every
        measured pixel lifted, moved by ``T_target_source``, projected to the nearest pixel, the
        nearest surface kept (a z-buffer); 0 where nothing lands. ``fill`` closes the one-pixel
        cracks a forward warp leaves where the target samples the surface more densely."""
        st, tt = self.stacks[source], self.stacks[target]
        _, H, W = st.raw.shape
        _, Ht, Wt = tt.raw.shape
        rows, cols = np.mgrid[0:H, 0:W]
        z = st.raw[frame].reshape(-1)
        ok = z > 0
        uv = np.stack([cols.reshape(-1), rows.reshape(-1)], axis=1)[ok].astype(np.float64)
        p = transform(relative(T_ref_cam[source], T_ref_cam[target]), backproject(self.K[source], uv, z[ok]))
        front = p[:, 2] > 1e-6
        q = np.round(project(self.K[target], p[front])).astype(np.int64)
        zt = p[front, 2]
        inside = (q[:, 0] >= 0) & (q[:, 0] < Wt) & (q[:, 1] >= 0) & (q[:, 1] < Ht)
        buf = np.full(Ht * Wt, np.inf)
        np.minimum.at(buf, q[inside, 1] * Wt + q[inside, 0], zt[inside])
        buf[~np.isfinite(buf)] = 0.0
        out: FloatArray = buf.reshape(Ht, Wt)
        return fill_cracks(out) if fill else out


def fill_cracks(depth: FloatArray, min_neighbours: int = 5) -> FloatArray:
    """Empty pixels (0) with at least ``min_neighbours`` of their 8 neighbours measured take the
    nearest (smallest) of those depths; the outline of a surface does not grow."""
    valid = depth > 0
    n = cv2.filter2D(
        valid.astype(np.float32), -1, np.ones((3, 3), np.float32), borderType=cv2.BORDER_CONSTANT
    )
    nearest = cv2.erode(np.where(valid, depth, np.inf).astype(np.float32), np.ones((3, 3), np.uint8))
    hole = ~valid & (np.round(n) >= min_neighbours) & np.isfinite(nearest)
    out: FloatArray = np.where(hole, nearest.astype(np.float64), depth)
    return out


def depth_residuals(
    scene: Scene, T_ref_cam: dict[str, FloatArray], max_m: float = MAX_RESIDUAL_M
) -> FloatArray:
    """All camera pairs' depth disagreements (m) under poses ``T_ref_cam``, pooled (see
    :meth:`RigDepth.pair_residuals`)."""
    pairs = RigDepth(scene).pair_residuals(T_ref_cam, max_m)
    return np.concatenate([p.residuals_m for p in pairs]) if pairs else np.zeros(0)


@dataclass(frozen=True)
class ResidualSeries:
    """The depth disagreements of every camera pair under one set of poses."""

    label: str
    pairs: list[PairResiduals]

    @property
    def pooled_m(self) -> FloatArray:
        return np.concatenate([p.residuals_m for p in self.pairs]) if self.pairs else np.zeros(0)

    @property
    def median_m(self) -> float:
        r = self.pooled_m
        return float(np.median(r)) if len(r) else float("nan")

    @property
    def compared(self) -> int:
        return sum(p.compared for p in self.pairs)


def residual_medians_mm(series: Sequence[ResidualSeries]) -> dict[str, float]:
    """Median disagreement (mm) per series label."""
    return {s.label: s.median_m * 1000.0 for s in series}


def before_poses(calib: Calibration, scene: Scene | None) -> tuple[dict[str, FloatArray] | None, str]:
    """The poses the calibration started from and where they came from: the calibration's
    ``stats.prior.T_ref_cam`` when present (null entries: cameras the prior did not place), else
    the scene's ``priors``, else None with the reason."""
    prior = calib.stats.get("prior")
    if isinstance(prior, dict) and prior.get("T_ref_cam") is not None:
        doc = prior["T_ref_cam"]
        if not isinstance(doc, dict):
            raise SceneError(
                "calibration: stats.prior.T_ref_cam: expected an object mapping camera ids to 4x4"
            )
        out = {}
        for cid, T in doc.items():
            if T is None:
                continue
            try:
                out[cid] = check_pose_matrix(T, f"calibration: stats.prior.T_ref_cam.{cid}")
            except ValueError as exc:
                raise SceneError(str(exc)) from exc
        return out, "the calibration's stats.prior.T_ref_cam"
    if scene is not None and scene.priors:
        return dict(scene.priors), "the scene's priors"
    return None, (
        "no 'before' series: the calibration has no stats.prior.T_ref_cam and "
        + ("no scene was given" if scene is None else "the scene has no priors")
    )


def draw_residual_histogram(series: Sequence[ResidualSeries], size: tuple[int, int] = (800, 460)) -> Image:
    """Histograms (2 mm bins, 0-100 mm, percent of each series' points) of the pooled depth
    disagreement, one outline per series, with its median dashed."""
    W, H = size
    img = _canvas(W, H)
    edges = np.linspace(0.0, MAX_RESIDUAL_M * 1000, 51)
    hists = []
    for s in series:
        r = s.pooled_m * 1000
        h, _ = np.histogram(r, bins=edges)
        hists.append(100.0 * h / max(len(r), 1))
    top = max([float(h.max()) for h in hists if len(h)] + [1.0]) * 1.12
    ax = PlotAxes(70, 70, W - 30, H - 60, (0.0, float(edges[-1])), (0.0, top))
    ax.draw(img, "depth disagreement between camera pairs", "|p_z - D_j| (mm)", "points (%)")
    colors = [BEFORE_COLOR if s.label == "before" else AFTER_COLOR for s in series]
    items = []
    for s, h, color in zip(series, hists, colors, strict=True):
        xs = np.repeat(edges, 2)[1:-1]
        ys = np.repeat(h, 2)
        line = ax.px(np.concatenate([[edges[0]], xs, [edges[-1]]]), np.concatenate([[0.0], ys, [0.0]]))
        overlay = img.copy()
        cv2.fillPoly(overlay, [_pts(line)], color, cv2.LINE_AA)
        img[:] = cv2.addWeighted(overlay, 0.18, img, 0.82, 0)
        _polyline(img, line, color, 2)
        med = s.median_m * 1000
        if math.isfinite(med):
            u = ax.px(med, 0)[0, 0]
            _dashed(img, (u, ax.bottom), (u, ax.top), color)
        items.append((f"{s.label}: median {med:.1f} mm, {len(s.pooled_m)} pts", color))
    _legend(img, items, ax.right - 8, ax.top + 8)
    return img


def _colorize(values: FloatArray, lo: float, hi: float, cmap: int) -> Image:
    """Colour-map a float map over [lo, hi]; 0 (nothing) is dark grey."""
    norm = np.clip((values - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    img: Image = np.asarray(cv2.applyColorMap((norm * 255).astype(np.uint8), cmap), dtype=np.uint8)
    img[values <= 0] = (48, 48, 48)
    return img


def draw_reprojection(
    rig: RigDepth,
    source: str,
    target: str,
    series: Sequence[tuple[str, dict[str, FloatArray]]],
    frame: int = 0,
    panel_width: int = 320,
) -> Image:
    """Top row: camera ``target``'s depth, then ``source``'s depth re-projected into it under each
    set of poses (same colour scale); bottom row: |re-projected - target| (0-50 mm) where both
    exist. Agreement shows as matching colours above and dark below."""
    D_t = rig.stacks[target].raw[frame]
    Ht, Wt = D_t.shape
    ph = round(Ht * panel_width / Wt)
    valid = D_t[D_t > 0]
    lo, hi = (float(np.percentile(valid, 2)), float(np.percentile(valid, 98))) if len(valid) else (0.0, 1.0)
    diff_max = 0.05

    def fit(x: Image) -> Image:
        out: Image = np.asarray(
            cv2.resize(x, (panel_width, ph), interpolation=cv2.INTER_NEAREST), dtype=np.uint8
        )
        return out

    top = [(f"{target} depth", fit(_colorize(D_t, lo, hi, cv2.COLORMAP_TURBO)))]
    bottom: list[tuple[str, Image]] = [("", np.full((ph, panel_width, 3), 255, dtype=np.uint8))]
    for label, T in series:
        Wp = rig.warp(source, target, T, frame)
        top.append((f"{source} -> {target}, {label}", fit(_colorize(Wp, lo, hi, cv2.COLORMAP_TURBO))))
        both = (Wp > 0) & (D_t > 0)
        d = np.where(both, np.abs(Wp - D_t), 0.0)
        dimg = _colorize(np.where(both, np.maximum(d, 1e-6), 0.0), 0.0, diff_max, cv2.COLORMAP_INFERNO)
        bottom.append((f"|difference|, {label}", fit(dimg)))
    n = len(top)
    gap, head = 10, 26
    Wc = n * panel_width + (n + 1) * gap
    Hc = 2 * (ph + head) + 3 * gap + 40
    img = _canvas(Wc, Hc)
    for row, panels in enumerate((top, bottom)):
        y0 = gap + row * (ph + head + gap) + head
        for k, (label, p) in enumerate(panels):
            x0 = gap + k * (panel_width + gap)
            if label:
                img[y0 : y0 + ph, x0 : x0 + panel_width] = p
                _text(img, label, x0 + panel_width / 2, y0 - 8, align="center", scale=0.45)
    legend = (
        f"frame {frame}; depth {lo:.2f}-{hi:.2f} m (turbo); |difference| 0-{diff_max * 1000:.0f} mm "
        "(inferno); grey: no depth"
    )
    _text(img, legend, Wc / 2, Hc - 16, align="center", scale=0.42)
    return img


# --------------------------------------------------------------------------------------------
# history


def _sigma(val: Any, where: str) -> float:
    if val is None:
        return float("nan")
    if isinstance(val, bool) or not isinstance(val, int | float):
        raise SceneError(f"{where}: expected a number or null, got {val!r:.60}")
    return float(val)


def parse_history(doc: Any, where: str = "history") -> list[dict[str, Any]]:
    """Validate calibration versions (a list of ``{"version", "batch_index", "cameras": {id:
    {"T_ref_cam", "sigma_rot_deg", "sigma_trans_m"}}}``, or the service's ``{"versions": [...]}``
    envelope) into the same shape with float64 4x4 poses and float sigmas (null -> NaN), sorted
    by version. Raises :class:`SceneError` naming the entry."""
    versions = doc["versions"] if isinstance(doc, dict) and "versions" in doc else doc
    if not isinstance(versions, list):
        raise SceneError(
            f"{where}: expected a JSON list of calibration versions, got {type(versions).__name__}"
        )
    out: list[dict[str, Any]] = []
    for n, v in enumerate(versions):
        w = f"{where}: versions[{n}]"
        if not isinstance(v, dict):
            raise SceneError(f"{w}: expected an object with version and cameras")
        version = v.get("version")
        if isinstance(version, bool) or not isinstance(version, int):
            raise SceneError(f"{w}.version: expected an integer, got {version!r:.60}")
        cams = v.get("cameras")
        if not isinstance(cams, dict):
            raise SceneError(f"{w}.cameras: expected an object mapping camera ids to estimates")
        parsed = {}
        for cid, c in cams.items():
            wc = f"{w}.cameras.{cid}"
            if not isinstance(c, dict) or "T_ref_cam" not in c:
                raise SceneError(f"{wc}: expected an object with T_ref_cam, sigma_rot_deg, sigma_trans_m")
            try:
                T = check_pose_matrix(c["T_ref_cam"], f"{wc}.T_ref_cam")
            except ValueError as exc:
                raise SceneError(str(exc)) from exc
            parsed[cid] = {
                "T_ref_cam": T,
                "sigma_rot_deg": _sigma(c.get("sigma_rot_deg"), f"{wc}.sigma_rot_deg"),
                "sigma_trans_m": _sigma(c.get("sigma_trans_m"), f"{wc}.sigma_trans_m"),
            }
        out.append({"version": version, "batch_index": v.get("batch_index"), "cameras": parsed})
    out.sort(key=lambda e: int(e["version"]))
    return out


def convergence_series(
    history: list[dict[str, Any]], reference: str, ground_truth: dict[str, FloatArray] | None = None
) -> dict[str, dict[str, FloatArray]]:
    """Per non-reference camera, over the versions (NaN where a version lacks it): ``version``,
    ``sigma_trans_mm`` and, given a ground truth, ``trans_err_mm`` and ``rot_err_deg`` (each
    version's poses taken relative to its own reference camera, as :func:`pose_errors` does)."""
    ids: list[str] = []
    for e in history:
        ids += [c for c in e["cameras"] if c != reference and c not in ids]
    versions = np.array([float(e["version"]) for e in history])
    out: dict[str, dict[str, FloatArray]] = {}
    for cid in ids:
        sig = np.full(len(history), np.nan)
        terr = np.full(len(history), np.nan)
        rerr = np.full(len(history), np.nan)
        for n, e in enumerate(history):
            cam = e["cameras"].get(cid)
            if cam is None:
                continue
            sig[n] = cam["sigma_trans_m"] * 1000.0
            if ground_truth is not None and reference in ground_truth and cid in ground_truth:
                est = {c: v["T_ref_cam"] for c, v in e["cameras"].items()}
                if reference in est:
                    errs = pose_errors(
                        {reference: ground_truth[reference], cid: ground_truth[cid]}, est, reference
                    )
                    terr[n], rerr[n] = errs.trans_mm[cid], errs.rot_deg[cid]
        series = {"version": versions, "sigma_trans_mm": sig}
        if ground_truth is not None:
            series |= {"trans_err_mm": terr, "rot_err_deg": rerr}
        out[cid] = series
    return out


def draw_convergence(
    series: dict[str, dict[str, FloatArray]], camera_ids: Sequence[str], width: int = 800
) -> Image:
    """One panel per quantity (1-sigma translation; translation and rotation error when the series
    have them) against the calibration version, a line per camera, legend in the first panel."""
    panels = [("sigma_trans_mm", "1-sigma translation", "mm")]
    if any("trans_err_mm" in s for s in series.values()):
        panels += [
            ("trans_err_mm", "translation error vs ground truth", "mm"),
            ("rot_err_deg", "rotation error vs ground truth", "deg"),
        ]
    ph = 300
    img = _canvas(width, ph * len(panels))
    versions = np.concatenate([s["version"] for s in series.values()]) if series else np.array([0.0, 1.0])
    vlo, vhi = float(np.min(versions)), float(np.max(versions))
    xlim = (vlo - 0.5, vhi + 0.5)
    for k, (key, title, unit) in enumerate(panels):
        vals = np.concatenate([s[key] for s in series.values()]) if series else np.zeros(0)
        finite = vals[np.isfinite(vals)]
        ylim = (0.0, float(finite.max()) * 1.15 if len(finite) and finite.max() > 0 else 1.0)
        ax = PlotAxes(80, k * ph + 60, width - 30, (k + 1) * ph - 50, xlim, ylim)
        ax.draw(img, title, "calibration version", unit, integer_x=True)
        items = []
        for cid, s in series.items():
            color = camera_color(list(camera_ids).index(cid) if cid in camera_ids else len(camera_ids))
            x, y = s["version"], s[key]
            ok = np.isfinite(y)
            # a line through consecutive known values; unknown ones leave a gap
            for n in range(len(x) - 1):
                if ok[n] and ok[n + 1]:
                    _polyline(img, ax.px(x[n : n + 2], y[n : n + 2]), color, 2)
            for p in ax.px(x[ok], y[ok]):
                cv2.circle(img, (int(p[0]), int(p[1])), 3, color, -1, cv2.LINE_AA)
            items.append((cid, color))
        if k == 0:
            _legend(img, items, ax.right - 8, ax.top + 8)
    return img


# --------------------------------------------------------------------------------------------
# the page


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}" if math.isfinite(v) else "-"
    return html.escape(str(v))


_CSS = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th { background: #f2f2f2; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; } figure { margin: 1em 0 2em; }
.note { color: #555; }
"""


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _camera_rows(calib: Calibration, poses: dict[str, FloatArray], gt: dict[str, FloatArray] | None) -> str:
    errs = None
    if gt is not None and calib.reference in gt:
        errs = pose_errors(
            {c: T for c, T in gt.items() if c in poses or c == calib.reference}, poses, calib.reference
        )
    header = [
        "camera",
        "x (mm)",
        "y (mm)",
        "z (mm)",
        "|t| (mm)",
        "rotation (deg)",
        "sigma_rot_deg",
        "sigma_trans (mm)",
    ]
    if errs is not None:
        header += ["rot error (deg)", "trans error (mm)"]
    rows = []
    for cid, T in poses.items():
        est = calib.cameras[cid]
        t = T[:3, 3] * 1000
        name = html.escape(cid) + (" (reference)" if cid == calib.reference else "")
        row = [
            name,
            *(f"{v:.1f}" for v in t),
            f"{np.linalg.norm(t):.1f}",
            f"{rotation_angle_deg(T[:3, :3]):.3f}",
            _fmt(est.sigma_rot_deg, 4),
            _fmt(est.sigma_trans_m * 1000, 3),
        ]
        if errs is not None:
            row += [_fmt(errs.rot_deg.get(cid), 3), _fmt(errs.trans_mm.get(cid), 2)]
        rows.append(row)
    return _table(header, rows)


def _events(stats: dict[str, Any]) -> str:
    events = stats.get("events")
    if not events:
        return '<p class="note">No events.</p>'
    rows = []
    for ev in events:
        if isinstance(ev, dict):
            rows.append([_fmt(ev.get("type")), _fmt(ev.get("camera")), _fmt(ev.get("batch"))])
        else:
            rows.append([_fmt(ev), "", ""])
    return _table(["event", "camera", "batch"], rows)


def _scalar_stats(stats: dict[str, Any]) -> str:
    rows = [
        [html.escape(str(k)), _fmt(v, 4)]
        for k, v in stats.items()
        if isinstance(v, int | float | str) and not isinstance(v, bool)
    ]
    return _table(["stat", "value"], rows) if rows else ""


def _figure(src: str, caption: str) -> str:
    return (
        f'<figure><img src="{html.escape(src)}" alt="{html.escape(caption)}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def write_report(
    calibration: Calibration | dict[str, Any],
    out_dir: Path,
    scene: Scene | None = None,
    history: list[dict[str, Any]] | None = None,
) -> Path:
    """Write ``out_dir/index.html`` with its PNGs (``rig_3d``, ``rig_top``; with a scene
    ``residuals`` and ``reprojection``; with a history ``convergence``) and ``summary.json`` (the
    numbers behind the plots). ``calibration`` is a :class:`Calibration` or its
    ``gmac-calibration/1`` JSON; ``history`` the service's calibration versions. Returns the path
    of ``index.html``. Raises :class:`SceneError` for inconsistent input, ``OSError`` when the
    folder cannot be written."""
    calib = calibration if isinstance(calibration, Calibration) else calibration_from_json(calibration)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses = rig_poses(calib)
    if scene is not None:
        missing = [c for c in calib.cameras if c not in scene.camera_ids]
        if missing:
            raise SceneError(
                f"scene{'' if scene.root is None else ' ' + str(scene.root)}: cameras "
                f"{', '.join(scene.camera_ids)} do not match the calibration's "
                f"(no camera {', '.join(missing)})"
            )
    versions = parse_history(history) if history is not None else None
    ids = list(poses)
    summary: dict[str, Any] = {"reference": calib.reference, "cameras": ids, "images": []}
    notes: list[str] = []
    figures: list[str] = []

    _write_png(out / "rig_3d.png", draw_rig_3d(poses, scene))
    figures.append(_figure("rig_3d.png", "The rig in 3-D: a frustum per camera (filled tab: image top)."))
    top, view = draw_rig_top(calib, scene.ground_truth if scene is not None else None)
    _write_png(out / "rig_top.png", top)
    figures.append(
        _figure(
            "rig_top.png",
            f"The rig in the {_AXIS_NAMES[view.plane[0]]}-{_AXIS_NAMES[view.plane[1]]} plane with "
            f"{ELLIPSE_SIGMA:g}-sigma position ellipses"
            + (f" drawn x{view.exaggeration:g}." if view.exaggeration != 1 else "."),
        )
    )
    summary["images"] += ["rig_3d.png", "rig_top.png"]
    summary["ellipses"] = {
        c: None if e is None else {"major_m": e.major_m, "minor_m": e.minor_m, "angle_deg": e.angle_deg}
        for c, e in view.ellipses.items()
    }
    summary["ellipse_exaggeration"] = view.exaggeration

    pair_html = ""
    if scene is None:
        notes.append("No scene given: no depth residuals or re-projection.")
    else:
        rig = RigDepth(scene, cameras=ids)
        before, before_note = before_poses(calib, scene)
        series: list[ResidualSeries] = []
        pose_sets: list[tuple[str, dict[str, FloatArray]]] = []
        if before is not None:
            pose_sets.append(("before", before))
            notes.append(f"'before' poses: {before_note}.")
        else:
            notes.append(before_note + ".")
        pose_sets.append(("calibration", poses))
        series = [ResidualSeries(label, rig.pair_residuals(T)) for label, T in pose_sets]
        after = series[-1]
        summary["before_source"] = before_note if before is not None else None
        summary["residual_median_mm"] = residual_medians_mm(series)
        summary["residual_points"] = {s.label: len(s.pooled_m) for s in series}
        if after.pairs and after.compared > 0:
            _write_png(out / "residuals.png", draw_residual_histogram(series))
            figures.append(
                _figure(
                    "residuals.png",
                    "Depth disagreement of every camera pair (camera i's depth moved into camera j, "
                    f"|p_z - D_j| on clean surfaces, up to {MAX_RESIDUAL_M * 1000:.0f} mm).",
                )
            )
            best = max(after.pairs, key=lambda p: p.compared)
            _write_png(out / "reprojection.png", draw_reprojection(rig, best.source, best.target, pose_sets))
            figures.append(
                _figure(
                    "reprojection.png",
                    f"Camera {best.source}'s depth re-projected into camera {best.target} "
                    "(the pair with the most overlap), next to its own depth.",
                )
            )
            summary["images"] += ["residuals.png", "reprojection.png"]
            summary["reprojection_pair"] = [best.source, best.target]
            by_label = {s.label: {(p.source, p.target): p for p in s.pairs} for s in series}
            rows = []
            for p in after.pairs:
                b = by_label.get("before", {}).get((p.source, p.target))
                rows.append(
                    [
                        html.escape(f"{p.source} -> {p.target}"),
                        str(p.compared),
                        _fmt(b.median_m * 1000 if b is not None else None, 2),
                        _fmt(p.median_m * 1000, 2),
                    ]
                )
            pair_html = "<h2>Depth disagreement per pair</h2>" + _table(
                ["pair", "overlap (points)", "median before (mm)", "median calibration (mm)"], rows
            )
        else:
            notes.append(
                "The scene's cameras share no depth overlap under the calibration: no residual plots."
            )

    if versions is not None:
        if versions:
            gt = scene.ground_truth if scene is not None else None
            conv = convergence_series(versions, calib.reference, gt)
            _write_png(out / "convergence.png", draw_convergence(conv, ids))
            figures.append(
                _figure(
                    "convergence.png",
                    f"The estimate over {len(versions)} calibration versions"
                    + (" against the scene's ground truth." if gt else "."),
                )
            )
            summary["images"].append("convergence.png")
            summary["convergence"] = {c: {k: v.tolist() for k, v in s.items()} for c, s in conv.items()}
        else:
            notes.append("The history holds no versions: no convergence plot.")

    gt = scene.ground_truth if scene is not None else None
    batches = calib.stats.get("batches")
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8"><title>GMAC calibration report</title>',
        f"<style>{_CSS}</style></head><body>",
        "<h1>GMAC calibration report</h1>",
        "<ul>",
        f"<li>Reference camera: <b>{html.escape(calib.reference)}</b></li>",
        f"<li>Cameras: {html.escape(', '.join(ids))}</li>",
        f"<li>Prior source: {html.escape(calib.prior_source or '-')}</li>",
        f"<li>Batches: {_fmt(batches)}</li>",
        "</ul>",
        "<h2>Cameras</h2>",
        '<p class="note">Translation and rotation of T_ref_cam (camera to reference); 1-sigma uncertainties'
        + ("; errors against the scene's ground truth." if gt else ".")
        + "</p>",
        _camera_rows(calib, poses, gt),
        "<h2>Plots</h2>",
        *figures,
        pair_html,
        "<h2>Events</h2>",
        _events(calib.stats),
        "<h2>Statistics</h2>",
        _scalar_stats(calib.stats),
    ]
    if notes:
        parts += ["<h2>Notes</h2>", "<ul>", *[f"<li>{html.escape(n)}</li>" for n in notes], "</ul>"]
    parts.append("</body></html>")
    index = out / "index.html"
    index.write_text("\n".join(p for p in parts if p) + "\n")
    summary["notes"] = notes
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=1) + "\n")
    return index
