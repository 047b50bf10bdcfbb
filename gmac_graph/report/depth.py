"""Agreement between camera pairs: each camera's depth moved into every other one and compared with
its depth there, and the grey levels both see at those points (histograms before vs after, a
matrix per pair, one pair's points re-projected under each set of poses)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from gmac_graph.depth import DepthStack, sample_level
from gmac_graph.geometry import backproject, check_pose_matrix, project, relative, transform
from gmac_graph.options import SolveOptions
from gmac_graph.report.plotting import figure
from gmac_graph.scene import Calibration, Scene, SceneError
from gmac_graph.solve import batch_from_scene

FloatArray = NDArray[np.float64]
MAX_RESIDUAL_M = 0.10  # disagreements beyond this are other surfaces (occlusions), not pose error


@dataclass(frozen=True)
class PairResiduals:
    """``source``'s depth in ``target``: |p_z - D_target| under the cut, the points that landed on
    a clean surface, and the grey-level correlation there (NaN without images, under 50 points)."""

    source: str
    target: str
    residuals_m: FloatArray
    compared: int
    image_zncc: float = math.nan

    @property
    def median_m(self) -> float:
        return float(np.median(self.residuals_m)) if len(self.residuals_m) else math.nan


def pooled(pairs: Sequence[PairResiduals]) -> FloatArray:
    """Every pair's disagreements (m) in one array."""
    return np.concatenate([p.residuals_m for p in pairs]) if pairs else np.zeros(0)


def _zncc(a: FloatArray, b: FloatArray) -> float:
    ok = len(a) >= 50 and a.std() > 0 and b.std() > 0
    return float(np.mean((a - a.mean()) * (b - b.mean())) / (a.std() * b.std())) if ok else math.nan


class RigDepth:
    """A scene's depth maps (and grey images, where it has them) of the cameras with depth."""

    def __init__(self, scene: Scene, cameras: Sequence[str] | None = None, grid_points: int = 20000) -> None:
        batch = batch_from_scene(scene, SolveOptions())
        keep = set(scene.camera_ids if cameras is None else cameras)
        self.stacks: dict[str, DepthStack] = {}
        self.K: dict[str, FloatArray] = {}
        self.grey: dict[str, list[NDArray[np.float32]]] = {}
        for n, (c, d) in enumerate(zip(batch.camera_ids, batch.depths, strict=True)):
            if d is not None and c in keep:
                self.stacks[c], self.K[c], imgs = d, batch.K[n], batch.images[n]
                if imgs is not None:
                    self.grey[c] = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float32) for im in imgs]
        self.ids, self.n_frames, self.grid_points = list(self.stacks), batch.n_frames, grid_points

    def project_pair(self, i: str, j: str, T_ref_cam: dict[str, FloatArray], f: int = 0) -> tuple[Any, ...]:
        """Camera i's clean pixels on a grid of about ``grid_points``, lifted with its depth, moved
        into j: their pixels (rows, cols) in i, pixels in j, |p_z - D_j| and where j's depth is clean."""
        st = self.stacks[i]
        step = max(1, round(math.sqrt(st.raw[0].size / self.grid_points)))
        rows, cols = (
            g.reshape(-1) for g in np.mgrid[0 : st.raw.shape[1] - 1 : step, 0 : st.raw.shape[2] - 1 : step]
        )
        keep = st.cells[f, rows, cols] & (st.raw[f, rows, cols] > 0)
        r, c = rows[keep], cols[keep]
        X = backproject(self.K[i], np.stack([c, r], 1).astype(np.float64), st.raw[f, r, c])
        p = transform(relative(T_ref_cam[i], T_ref_cam[j]), X)
        q = project(self.K[j], p)
        s = sample_level(self.stacks[j].level(0.0), np.full(len(p), f), q, want_grad=False)
        return r, c, q, np.abs(p[:, 2] - s.value), s.valid & (p[:, 2] > 1e-6)

    def pair_residuals(
        self, T_ref_cam: dict[str, FloatArray], max_m: float = MAX_RESIDUAL_M
    ) -> list[PairResiduals]:
        """Every ordered pair (i, j) of cameras with a pose: i's depth in j (:meth:`project_pair`)."""
        ids, out = [c for c in self.ids if c in T_ref_cam], []
        for i, j in ((i, j) for i in ids for j in ids if i != j):
            res, gi, gj, compared = [], [], [], 0
            for f in range(self.n_frames):
                r, c, q, d, ok = self.project_pair(i, j, T_ref_cam, f)
                compared, near = compared + int(ok.sum()), ok & (d < max_m)
                res.append(d[near])
                if i in self.grey and j in self.grey:
                    gi.append(self.grey[i][f][r[near], c[near]])
                    m = q[near].astype(np.float32).reshape(1, -1, 2)
                    gj.append(cv2.remap(self.grey[j][f], m, None, cv2.INTER_LINEAR).reshape(-1))
            zncc = _zncc(*(np.concatenate(g).astype(np.float64) for g in (gi, gj))) if gi else math.nan
            out.append(PairResiduals(i, j, np.concatenate(res), compared, zncc))
        return out


def before_poses(calib: Calibration, scene: Scene | None) -> tuple[dict[str, FloatArray] | None, str]:
    """The poses the calibration started from and their source: its ``stats.prior.T_ref_cam``
    (null entries skipped), else the scene's ``priors``, else None with the reason."""
    prior = calib.stats.get("prior")
    if isinstance(prior, dict) and prior.get("T_ref_cam") is not None:
        doc = prior["T_ref_cam"]
        where = "calibration: stats.prior.T_ref_cam"
        if not isinstance(doc, dict):
            raise SceneError(f"{where}: expected an object mapping camera ids to 4x4")
        try:
            out = {c: check_pose_matrix(T, f"{where}.{c}") for c, T in doc.items() if T is not None}
        except ValueError as exc:
            raise SceneError(str(exc)) from exc
        return out, "the calibration's stats.prior.T_ref_cam"
    if scene is not None and scene.priors:
        return dict(scene.priors), "the scene's priors"
    why = "no scene was given" if scene is None else "the scene has no priors"
    return None, f"no 'before' series: the calibration has no stats.prior.T_ref_cam and {why}"


def draw_residual_histogram(series: dict[str, list[PairResiduals]]) -> Figure:
    """Histograms (2 mm bins to 100 mm, percent of each series' points), medians dashed."""
    ax = (fig := figure(8, 4.6)).add_subplot()
    for label, pairs in series.items():
        r, color = pooled(pairs) * 1000, "tab:orange" if label == "before" else "tab:blue"
        med, w = float(np.median(r)) if len(r) else math.nan, np.full(len(r), 100 / max(len(r), 1))
        bins = list(np.linspace(0.0, MAX_RESIDUAL_M * 1000, 51))
        ax.hist(r, bins, weights=w, histtype="stepfilled", alpha=0.2, color=color)
        ax.hist(r, bins, weights=w, histtype="step", lw=2, color=color, label=f"{label}: median {med:.1f} mm")
        ax.axvline(med, color=color, ls="--")
    ax.set(xlabel="|p_z - D_j| (mm)", ylabel="points (%)", title="depth disagreement between camera pairs")
    ax.legend()
    ax.grid(True, alpha=0.4)
    return fig


def draw_reprojection(rig: RigDepth, source: str, target: str, series: dict[str, Any]) -> Figure:
    """Per set of poses, ``source``'s depth points re-projected onto ``target``'s depth image,
    coloured by their disagreement with it (0-50 mm)."""
    D_t = rig.stacks[target].raw[0]
    (H, W), cell = D_t.shape, max(2, round(math.sqrt(D_t.size / rig.grid_points)))
    axes = (fig := figure(4.2 * len(series), 3.9)).subplots(1, len(series), squeeze=False)[0]
    for ax, (label, T) in zip(axes, series.items(), strict=True):
        _, _, q, d, ok = rig.project_pair(source, target, T)
        M = np.full((H // cell + 1, W // cell + 1), np.nan)  # a cell per grid point: a mosaic, not a scatter
        u, v = (np.round(q[ok]) // cell).astype(np.int64).T
        inside = (u >= 0) & (u < M.shape[1]) & (v >= 0) & (v < M.shape[0])
        M[v[inside], u[inside]] = np.minimum(d[ok][inside], 0.05) * 1000
        ax.imshow(np.ma.masked_equal(D_t, 0), cmap="gray")
        im = ax.imshow(np.ma.masked_invalid(M), cmap="inferno", vmin=0, vmax=50, extent=(0, W, H, 0))
        ax.set(xlim=(0, W), ylim=(H, 0), title=f"{source} -> {target}, {label}")
        ax.set_axis_off()
    fig.colorbar(im, ax=axes, label="|p_z - D_j| (mm)", shrink=0.8)
    return fig


def draw_pair_matrix(pairs: Sequence[PairResiduals], camera_ids: Sequence[str]) -> Figure:
    """Row i, column j: camera i's depth in camera j, its median disagreement (mm) and, with images,
    the grey-level correlation at the shared points (1: the same picture)."""
    ids = [c for c in camera_ids if any(p.source == c for p in pairs)]
    M = np.full((2, len(ids), len(ids)), np.nan)
    for p in pairs:
        M[:, ids.index(p.source), ids.index(p.target)] = p.median_m * 1000, p.image_zncc
    panels = [("median depth disagreement (mm)", "viridis_r", 0.0, "{:.1f}")]
    if np.isfinite(M[1]).any():
        panels.append(("image agreement (grey-level correlation)", "viridis", 1.0, "{:.2f}"))
    fig = figure(4.6 * len(panels), 4.4)
    for k, (title, cmap, top, fmt) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        im = ax.imshow(np.ma.masked_invalid(M[k]), cmap=cmap, vmin=-top if top else None, vmax=top)
        for (r, c), v in np.ndenumerate(M[k]):
            ax.text(c, r, fmt.format(v) if math.isfinite(v) else "", ha="center", va="center", color="w")
        ax.set_xticks(range(len(ids)), ids)
        ax.set_yticks(range(len(ids)), ids)
        ax.set(xlabel="into camera", ylabel="depth of camera", title=title)
        fig.colorbar(im, ax=ax, shrink=0.8)
    return fig
