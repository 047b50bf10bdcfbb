"""Agreement between camera pairs: each camera's depth moved into every other one and compared with
its depth there (histograms before vs after, one pair's points re-projected under each set of
poses), and per pair :mod:`gmac_graph.measure.metrics`' depth disagreement and image agreement (matrices)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from gmac_graph.geometry import backproject, check_pose_matrix, project, relative, transform
from gmac_graph.io.scene import Calibration, Scene, SceneError
from gmac_graph.measure.depth import DepthStack, sample_level
from gmac_graph.measure.metrics import depth_disagreement, image_agreement
from gmac_graph.options import SolveOptions
from gmac_graph.report.plotting import figure
from gmac_graph.rig import batch_from_scene

FloatArray = NDArray[np.float64]
MAX_RESIDUAL_M = 0.10  # disagreements beyond this are other surfaces (occlusions), not pose error


@dataclass(frozen=True)
class PairResiduals:
    """``source``'s depth in ``target``: |p_z - D_target| under the cut and the points that landed
    on a clean surface of the target."""

    source: str
    target: str
    residuals_m: FloatArray
    compared: int

    @property
    def median_m(self) -> float:
        return float(np.median(self.residuals_m)) if len(self.residuals_m) else math.nan


def pooled(pairs: Sequence[PairResiduals]) -> FloatArray:
    """Every pair's disagreements (m) in one array."""
    return np.concatenate([p.residuals_m for p in pairs]) if pairs else np.zeros(0)


class RigDepth:
    """A scene's depth maps (and images, where it has them) of the cameras with depth."""

    def __init__(self, scene: Scene, cameras: Sequence[str] | None = None, grid_points: int = 20000) -> None:
        batch = batch_from_scene(scene, SolveOptions())
        keep = set(scene.camera_ids if cameras is None else cameras)
        self.stacks: dict[str, DepthStack] = {}
        self.K: dict[str, FloatArray] = {}
        self.images: dict[str, list[NDArray[np.uint8]]] = {}
        for n, (c, d) in enumerate(zip(batch.camera_ids, batch.depths, strict=True)):
            if d is not None and c in keep:
                self.stacks[c], self.K[c], imgs = d, batch.K[n], batch.images[n]
                if imgs is not None:
                    self.images[c] = imgs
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
            res, compared = [], 0
            for f in range(self.n_frames):
                _, _, _, d, ok = self.project_pair(i, j, T_ref_cam, f)
                compared += int(ok.sum())
                res.append(d[ok & (d < max_m)])
            out.append(PairResiduals(i, j, np.concatenate(res), compared))
        return out

    def pair_matrices(self, T_ref_cam: dict[str, FloatArray]) -> tuple[list[str], FloatArray, FloatArray]:
        """Per pair of cameras (symmetric matrices): the median depth disagreement (mm) and the image
        agreement (band-passed NCC where depth carries one image into the other; NaN without
        images), both as :mod:`gmac_graph.measure.metrics` scores the whole rig."""
        ids = [c for c in self.ids if c in T_ref_cam]
        D, I = np.full((len(ids), len(ids)), np.nan), np.full((len(ids), len(ids)), np.nan)
        for a, b in itertools.combinations(range(len(ids)), 2):
            K = [self.K[ids[a]], self.K[ids[b]]]
            depths: list[DepthStack | None] = [self.stacks[ids[a]], self.stacks[ids[b]]]
            T = [T_ref_cam[ids[a]], T_ref_cam[ids[b]]]
            D[a, b] = D[b, a] = 1000 * depth_disagreement(K, depths, T)
            if ids[a] in self.images and ids[b] in self.images:
                images: list[list[NDArray[np.uint8]] | None] = [self.images[ids[a]], self.images[ids[b]]]
                I[a, b] = I[b, a] = image_agreement(K, depths, images, T)
        return ids, D, I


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


def draw_pair_matrix(ids: list[str], depth_mm: FloatArray, image: FloatArray) -> Figure:
    """The pair matrices of :meth:`RigDepth.pair_matrices` as heat maps with their values."""
    panels: list[tuple[FloatArray, str, str, Any, str]] = [
        (depth_mm, "median depth disagreement (mm)", "viridis_r", None, "{:.1f}")
    ]
    if np.isfinite(image).any():
        panels.append((image, "image agreement (band-passed NCC)", "viridis", (-1.0, 1.0), "{:.2f}"))
    fig = figure(4.6 * len(panels), 4.4)
    for k, (M, title, cmap, lim, fmt) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        im = ax.imshow(np.ma.masked_invalid(M), cmap=cmap, vmin=lim and lim[0], vmax=lim and lim[1])
        for (r, c), v in np.ndenumerate(M):
            ax.text(c, r, fmt.format(v) if math.isfinite(v) else "", ha="center", va="center", color="w")
        ax.set_xticks(range(len(ids)), ids)
        ax.set_yticks(range(len(ids)), ids)
        ax.set_title(title, fontsize=10)
        fig.colorbar(im, ax=ax, shrink=0.8)
    return fig
