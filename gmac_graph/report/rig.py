"""The rig in 3-D (frustums, position ellipsoids, weakest directions) and along its axis of least
spread (position ellipses). Poses are ``T_ref_cam`` (OpenCV axes, metres); ``cov`` is GTSAM's
Pose3 tangent covariance [rotation, translation], its translation block in the camera's axes."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from numpy.typing import NDArray

from gmac_graph.geometry import backproject, invert, transform
from gmac_graph.io.scene import Calibration, Scene, SceneError
from gmac_graph.report.plotting import camera_color, figure
from gmac_graph.report.status import camera_status

FloatArray = NDArray[np.float64]
ELLIPSE_SIGMA = 2.0
AXIS_NAMES = "xyz"
GENERIC = np.array([[-0.58, -0.41, 1.0], [0.58, -0.41, 1.0], [0.58, 0.41, 1.0], [-0.58, 0.41, 1.0]])


def rig_poses(calib: Calibration) -> dict[str, FloatArray]:
    """``T_ref_cam`` per camera re-expressed in the reference camera's frame."""
    if calib.reference not in calib.cameras:
        known = ", ".join(calib.cameras)
        raise SceneError(f"calibration: reference {calib.reference!r} has no entry in cameras ({known})")
    T_cam0_ref = invert(calib.cameras[calib.reference].T_ref_cam)
    return {cid: T_cam0_ref @ est.T_ref_cam for cid, est in calib.cameras.items()}


def position_covariance(cov: FloatArray, T_ref_cam: FloatArray) -> FloatArray | None:
    """(3, 3) covariance of the camera centre in reference axes (None when unknown, NaN)."""
    C, R = np.asarray(cov, dtype=np.float64), T_ref_cam[:3, :3]
    if C.shape != (6, 6) or not np.all(np.isfinite(C[3:, 3:])):
        return None
    S: FloatArray = R @ C[3:, 3:] @ R.T
    return (S + S.T) / 2


def ellipse_axes(cov: FloatArray, T: FloatArray | None = None, plane: tuple[int, int] = (0, 2)) -> Any:
    """The 2-sigma ellipse of the camera's position in the plane of reference axes ``plane``:
    ``{"major_m", "minor_m", "angle_deg"}`` (from the plane's first axis to its second), or None."""
    S = position_covariance(cov, np.eye(4) if T is None else T)
    if S is None:
        return None
    w, V = np.linalg.eigh(S[np.ix_(plane, plane)])
    major, minor = (ELLIPSE_SIGMA * math.sqrt(max(x, 0.0)) for x in (w[1], w[0]))
    return {"major_m": major, "minor_m": minor, "angle_deg": math.degrees(math.atan2(V[1, 1], V[0, 1]))}


def plot_plane(positions: FloatArray) -> tuple[int, int]:
    """The two reference axes with the largest spread of camera centres, x, z, y on ties."""
    spread = np.ptp(np.asarray(positions, dtype=np.float64).reshape(-1, 3), axis=0)
    a, b = sorted(sorted((0, 2, 1), key=lambda k: -round(float(spread[k]), 6))[:2])
    return a, b


def exaggeration(max_major_m: float, span_m: float) -> float:
    """A 1-2-5 factor that makes the largest ellipse about 5% of the span (1 when visible)."""
    want = 0.05 * span_m / max_major_m if max_major_m > 0 and span_m > 0 else 1.0
    mag = 10.0 ** math.floor(math.log10(max(want, 1.0)))
    return 1.0 if want <= 1.0 else max(m * mag for m in (1.0, 2.0, 5.0) if m * mag <= want)


def rig_size(P: FloatArray) -> float:
    """An eighth of the rig's extent (10 cm for a point rig): frustum depth and arrow length."""
    extent = float(np.ptp(P, axis=0).max()) if len(P) > 1 else 0.0
    return 0.125 * extent if extent > 1e-3 else 0.1


def frustum(T_ref_cam: FloatArray, K: Any, width: int, height: int, size: float) -> FloatArray:
    """Apex and image corners (5, 3) in reference axes at depth ``size`` (K None: 60 x 45 deg)."""
    w, h = width - 1.0, height - 1.0
    corners = (
        GENERIC
        if K is None
        else backproject(np.asarray(K), np.array([[0, 0], [w, 0], [w, h], [0, h]]), np.ones(4))
    )
    out: FloatArray = transform(T_ref_cam, np.vstack([np.zeros(3), corners * size]))
    return out


def _up(P: Any) -> FloatArray:
    """OpenCV axes (y down) -> plot axes (x, z, -y), so that up is up."""
    return np.asarray(P, dtype=np.float64)[..., [0, 2, 1]] * np.array([1.0, 1.0, -1.0])


def draw_rig_3d(calib: Calibration, scene: Scene | None = None) -> tuple[Figure, float]:
    """Frustums (thick edge: the image's top), 2-sigma position ellipsoids as their principal rings
    (scaled by the returned factor when too small), weakest directions dashed."""
    poses, status = rig_poses(calib), camera_status(calib) or {}
    P = np.array([T[:3, 3] for T in poses.values()])
    s = rig_size(P)
    covs = {c: position_covariance(calib.cameras[c].cov, T) for c, T in poses.items()}
    majors = [2 * math.sqrt(max(np.linalg.eigvalsh(S).max(), 0)) for S in covs.values() if S is not None]
    gain, t = exaggeration(max(majors, default=0.0), 8 * s), np.linspace(0, 2 * math.pi, 61)
    ax: Any = (fig := figure(8, 6.4)).add_subplot(projection="3d")
    for n, (cid, T) in enumerate(poses.items()):
        cam = scene.camera(cid) if scene is not None and cid in scene.camera_ids else None
        F = _up(frustum(T, cam and cam.K, cam.width if cam else 2, cam.height if cam else 2, s))
        color, S, st = camera_color(n), covs[cid], status.get(cid)
        for k in range(1, 5):
            ax.plot(*F[[0, k]].T, color=color, lw=1)
        ax.plot(*F[[1, 2, 3, 4, 1]].T, color=color, lw=1.5)
        ax.plot(*F[[1, 2]].T, color=color, lw=4)
        ax.text(*F[0], f" {cid}" + (f" ({st['status']})" if st else ""), color=color, fontweight="bold")
        if S is not None:
            w, V = np.linalg.eigh(S)
            r = V * ELLIPSE_SIGMA * gain * np.sqrt(np.clip(w, 0, None))
            for i, j in ((0, 1), (1, 2), (0, 2)):
                ring = P[n] + np.outer(np.cos(t), r[:, i]) + np.outer(np.sin(t), r[:, j])
                ax.plot(*_up(ring).T, color=color, lw=0.8, alpha=0.7)
        if st is not None and st["axis"] is not None:
            ax.plot(*_up(P[n] + np.outer([-1.2, 1.2], st["axis"]) * s).T, color="0.15", lw=1.5, ls="--")
    lo, hi = np.sort(np.stack([_up(P - 1.5 * s), _up(P + 1.5 * s)]), axis=0)
    lo, hi = lo.min(axis=0), hi.max(axis=0)
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]), aspect="equal")
    ax.set(xlabel="x (m)", ylabel="z (m)", zlabel="-y (m, up)")
    ax.view_init(elev=25, azim=-60)
    title = f"the rig in 3-D: {ELLIPSE_SIGMA:g}-sigma ellipsoids" + (f" x{gain:g}" if gain != 1 else "")
    ax.set_title(title + "; dashed: weakest direction" * bool(status), fontsize=10)
    return fig, gain


def draw_rig_top(
    calib: Calibration, gt: dict[str, FloatArray] | None = None
) -> tuple[Figure, dict[str, Any]]:
    """Centres with viewing directions, 2-sigma ellipses (none where unknown, scaled by a stated
    factor when too small), weakest translation directions dashed, a ground truth's centres as +.
    Returns the figure and ``{"plane", "exaggeration", "ellipses"}``."""
    poses, status = rig_poses(calib), camera_status(calib) or {}
    P = np.array([T[:3, 3] for T in poses.values()])
    (a, b), s = plot_plane(P), rig_size(P)
    if gt and calib.reference in gt:
        gt = {c: invert(gt[calib.reference]) @ T for c, T in gt.items() if c in poses}
    ell = {c: ellipse_axes(calib.cameras[c].cov, T, (a, b)) for c, T in poses.items()}
    span = float(np.ptp(P[:, [a, b]], axis=0).max()) if len(P) > 1 else 0.0
    gain = exaggeration(max((e["major_m"] for e in ell.values() if e), default=0.0), span or 8 * s)
    ax: Any = (fig := figure(8, 6.2)).add_subplot()
    for n, (cid, T) in enumerate(poses.items()):
        color, c, e, st = camera_color(n), P[n, [a, b]], ell[cid], status.get(cid)
        if e is not None and e["major_m"] > 0:
            w, h = 2 * gain * e["major_m"], 2 * gain * e["minor_m"]
            ax.add_patch(Ellipse((c[0], c[1]), w, h, angle=e["angle_deg"], fill=False, color=color, lw=1.5))
        ax.annotate("", c + T[:3, 2][[a, b]] * s, c, arrowprops={"arrowstyle": "->", "color": color})
        ax.plot(*c, "o", color=color, ms=7)
        label = cid + (f" ({st['status']})" if st else "")
        ax.annotate(label, c, xytext=(6, -14), textcoords="offset points", color=color, fontweight="bold")
        if st is not None and st["kind"] == "translation" and st["axis"] is not None:
            ax.plot(*(c + np.outer([-0.8, 0.8], np.asarray(st["axis"])[[a, b]]) * s).T, color="0.15", ls="--")
        if gt and cid in gt:
            ax.plot(*gt[cid][:3, 3][[a, b]], "+", color="0.2", ms=12)
    ax.set(xlabel=f"{AXIS_NAMES[a]} (m)", ylabel=f"{AXIS_NAMES[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.15)
    ax.grid(True, alpha=0.4)
    notes = [f"{ELLIPSE_SIGMA:g}-sigma ellipses" + (f" drawn x{gain:g}" if gain != 1 else "")]
    notes += ["none where unknown"] * any(e is None for e in ell.values()) + ["+ ground truth"] * bool(gt)
    ax.set_title(f"the rig in the {AXIS_NAMES[a]}-{AXIS_NAMES[b]} plane: " + "; ".join(notes), fontsize=10)
    return fig, {"plane": (a, b), "exaggeration": gain, "ellipses": ell}
