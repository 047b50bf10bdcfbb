"""Scores: pose errors against ground truth, and two that need none: how well the cameras' depth
maps agree and how well their band-passed images correlate where depth carries one into another."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import backproject, project, relative, rotation_error_deg, translation_error_mm
from gmac_graph.measure.depth import DepthStack, sample_level
from gmac_graph.measure.photometric import band_pass, bilinear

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


@dataclass(frozen=True)
class Carried:
    """Camera i's depth pixels (every ``stride``-th, one frame) carried into camera j."""

    i: int
    j: int
    frame: NDArray[np.int64]  # (N,)
    uv_i: FloatArray  # (N, 2) the pixels in i
    p_j: FloatArray  # (N, 3) their points in j's axes
    uv_j: FloatArray  # (N, 2) where they land in j
    z_j: FloatArray  # (N,) j's depth there
    seen: NDArray[np.bool_]  # (N,) in front of j, inside its image, on valid depth


def carried_pixels(
    K: list[FloatArray], depths: list[DepthStack | None], T_ref_cam: list[FloatArray], stride: int = 4
) -> Iterator[Carried]:
    """Every ordered camera pair and frame: i's depth pixels moved into j at ``T_ref_cam``."""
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
            frame = np.full(len(uv), f, dtype=np.int64)
            for j, sj in enumerate(depths):
                if j == i or sj is None:
                    continue
                T_j_i = relative(T_ref_cam[i], T_ref_cam[j])
                p_j = X_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
                front = p_j[:, 2] > 0.05
                uv_j = project(K[j], np.where(front[:, None], p_j, 1.0))
                s = sample_level(sj.level(0.0), frame, uv_j, False)
                yield Carried(i, j, frame, uv, p_j, uv_j, s.value, front & s.valid)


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
    for c in carried_pixels(K, depths, T_ref_cam, stride):
        d = np.abs(c.p_j[:, 2] - c.z_j)[c.seen]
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
    for c in carried_pixels(K, depths, T_ref_cam, stride):
        bi, bj = bands[c.i], bands[c.j]
        if bi is None or bj is None:
            continue
        vis = c.seen & (np.abs(c.z_j - c.p_j[:, 2]) < 0.03 + 0.02 * c.p_j[:, 2])
        if vis.sum() < 200:
            continue
        a = bilinear(bi.value, c.frame[vis], c.uv_i[vis])
        b = bilinear(bj.value, c.frame[vis], c.uv_j[vis])
        a, b = a - a.mean(), b - b.mean()
        nccs.append(float(a @ b / max(np.sqrt((a @ a) * (b @ b)), 1e-12)))
    return float(np.median(nccs)) if nccs else float("nan")


def gain_corrected(
    depths: list[DepthStack | None], gains: list[tuple[float, float] | None]
) -> list[DepthStack | None]:
    """Each camera's depth with its calibrated sensor model applied: ``(z - offset) / gain`` (the
    calibration's ``depth_gain``, ``depth_offset_m``; None or a camera without depth: as measured).
    Where a calibration estimates the gains, its depth agreement is that of the corrected depth:
    the raw maps disagree by what the gains explain."""
    out: list[DepthStack | None] = []
    for d, g in zip(depths, gains, strict=True):
        if d is None or g is None or (g[0] == 1.0 and g[1] == 0.0):
            out.append(d)
        else:
            out.append(DepthStack(np.where(d.raw > 0, (d.raw - g[1]) / g[0], 0.0)))
    return out
