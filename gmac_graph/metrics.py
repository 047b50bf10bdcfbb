"""Scores: pose errors against ground truth, and two that need none: how well the cameras' depth
maps agree and how well their band-passed images correlate where depth carries one into another."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gmac_graph.depth import DepthStack, sample_level
from gmac_graph.geometry import backproject, project, relative, rotation_error_deg, translation_error_mm
from gmac_graph.photometric import band_pass, bilinear

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PoseErrors:
    rot_deg: dict[str, float]
    trans_mm: dict[str, float]

    @property
    def mean_rot_deg(self) -> float:
        return float(np.mean(list(self.rot_deg.values())))

    @property
    def mean_trans_mm(self) -> float:
        return float(np.mean(list(self.trans_mm.values())))


def pose_errors(gt: dict[str, FloatArray], est: dict[str, FloatArray], reference: str) -> PoseErrors:
    """Per non-reference camera: angle of ``R_gt^T R_est`` (deg) and ``|t_gt - t_est|`` (mm).
    Both pose sets are first expressed relative to their own reference camera."""
    inv_gt = np.linalg.inv(gt[reference])
    inv_est = np.linalg.inv(est[reference])
    rot, trans = {}, {}
    for cid in gt:
        if cid == reference or cid not in est:
            continue
        g = inv_gt @ gt[cid]
        e = inv_est @ est[cid]
        rot[cid] = rotation_error_deg(g, e)
        trans[cid] = translation_error_mm(g, e)
    return PoseErrors(rot_deg=rot, trans_mm=trans)


def depth_disagreement(
    K: list[FloatArray],
    depths: list[DepthStack | None],
    T_ref_cam: list[FloatArray],
    stride: int = 4,
    max_abs_m: float = 0.25,
) -> float:
    """Median over ordered camera pairs of the median |z_pred - z_j|: camera i's depth (every
    ``stride``-th pixel) moved into camera j and compared with j's depth there. Differences over
    ``max_abs_m`` (occlusions, pixels that see different surfaces) are left out of both."""
    medians = []
    for i, si in enumerate(depths):
        if si is None:
            continue
        F, H, W = si.raw.shape
        rows, cols = np.mgrid[0:H:stride, 0:W:stride]
        for f in range(F):
            z = si.raw[f, rows, cols].reshape(-1)
            ok = z > 0
            uv = np.stack([cols.reshape(-1), rows.reshape(-1)], axis=1)[ok].astype(np.float64)
            X_i = backproject(K[i], uv, z[ok])
            for j, sj in enumerate(depths):
                if j == i or sj is None:
                    continue
                T_j_i = relative(T_ref_cam[i], T_ref_cam[j])
                p_j = X_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
                s = sample_level(
                    sj.level(0.0), np.full(len(p_j), f, dtype=np.int64), project(K[j], p_j), False
                )
                d = np.abs(p_j[:, 2] - s.value)[s.valid & (p_j[:, 2] > 0)]
                d = d[d < max_abs_m]
                if len(d) > 50:
                    medians.append(float(np.median(d)))
    return float(np.median(medians)) if medians else float("nan")


def image_agreement(
    K: list[FloatArray],
    depths: list[DepthStack | None],
    images: list[list[NDArray[np.uint8]] | None],
    T_ref_cam: list[FloatArray],
    stride: int = 4,
    band: tuple[float, float] = (1.0, 4.0),
) -> float:
    """Median over ordered camera pairs of the normalized cross-correlation between camera i's
    band-passed image and camera j's at the pixels where i's depth carries them (only where j's
    depth agrees, so occluded pixels are left out). Needs no ground truth: 1 is perfect
    registration of the texture, 0 none. NaN without two cameras with depth and images."""
    bands = [None if ims is None else band_pass(ims, band) for ims in images]
    nccs = []
    for i, si in enumerate(depths):
        bi = bands[i]
        if si is None or bi is None:
            continue
        F, H, W = si.raw.shape
        rows, cols = np.mgrid[0:H:stride, 0:W:stride]
        for f in range(F):
            z = si.raw[f, rows, cols].reshape(-1)
            ok = z > 0
            uv = np.stack([cols.reshape(-1), rows.reshape(-1)], axis=1)[ok].astype(np.float64)
            X_i = backproject(K[i], uv, z[ok])
            frame = np.full(len(uv), f, dtype=np.int64)
            c_i = bilinear(bi.value, frame, uv)
            for j, sj in enumerate(depths):
                bj = bands[j]
                if j == i or sj is None or bj is None:
                    continue
                T_j_i = relative(T_ref_cam[i], T_ref_cam[j])
                p_j = X_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
                front = p_j[:, 2] > 0.05
                uv_j = project(K[j], np.where(front[:, None], p_j, 1.0))
                inside = (
                    front
                    & (uv_j[:, 0] >= 0)
                    & (uv_j[:, 0] <= W - 1)
                    & (uv_j[:, 1] >= 0)
                    & (uv_j[:, 1] <= H - 1)
                )
                s = sample_level(sj.level(0.0), frame, uv_j, False)
                vis = inside & s.valid & (np.abs(s.value - p_j[:, 2]) < 0.03 + 0.02 * p_j[:, 2])
                if vis.sum() < 200:
                    continue
                a = c_i[vis] - c_i[vis].mean()
                b = bilinear(bj.value, frame[vis], uv_j[vis])
                b = b - b.mean()
                nccs.append(float(a @ b / max(np.sqrt((a @ a) * (b @ b)), 1e-12)))
    return float(np.median(nccs)) if nccs else float("nan")
