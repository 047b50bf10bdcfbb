"""Scene in, calibration out: the offline path behind ``gmac calibrate``."""

from __future__ import annotations

import numpy as np

from gmac_graph.options import SolveOptions
from gmac_graph.scene import Calibration, CameraEstimate, Scene, SceneError
from gmac_graph.solve import SolveResult, batch_from_scene, sigmas_from_cov, solve_batch

PRIOR_SOURCES = ("scene",)


def initial_poses(scene: Scene, prior: str) -> list[np.ndarray]:
    """Initial ``T_ref_cam`` per camera from the chosen prior source (never the ground truth)."""
    if prior != "scene":
        raise SceneError(f"--prior: expected one of {', '.join(PRIOR_SOURCES)}, got {prior!r}")
    if not scene.priors:
        raise SceneError("priors: the scene has no 'priors' (expected {cam_id: T_ref_cam} for --prior scene)")
    missing = [c for c in scene.camera_ids if c not in scene.priors and c != scene.reference]
    if missing:
        raise SceneError(f"priors: no prior for camera(s) {', '.join(missing)} (expected one per camera)")
    return [scene.priors.get(c, np.eye(4)) for c in scene.camera_ids]


def calibration_from_result(scene: Scene, result: SolveResult, prior_source: str) -> Calibration:
    cams = {}
    for cid, T, cov in zip(scene.camera_ids, result.T_ref_cam, result.cov, strict=True):
        rot, trans = sigmas_from_cov(cov)
        cams[cid] = CameraEstimate(T_ref_cam=T, sigma_rot_deg=rot, sigma_trans_m=trans, cov=cov)
    return Calibration(reference=scene.reference, cameras=cams, prior_source=prior_source, stats=result.stats)


def calibrate_scene(scene: Scene, options: SolveOptions | None = None, prior: str = "scene") -> Calibration:
    """Batch-solve all of a scene's frames from the chosen prior."""
    opt = options or SolveOptions()
    T_init = initial_poses(scene, prior)
    result = solve_batch(batch_from_scene(scene, opt), T_init, opt)
    return calibration_from_result(scene, result, prior)
