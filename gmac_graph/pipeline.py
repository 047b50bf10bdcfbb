"""Scene in, calibration out: the offline path behind ``gmac calibrate``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gmac_graph.engine import Engine, EngineOptions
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


def calibrate_stream(
    scene: Scene,
    options: EngineOptions | None = None,
    prior: str = "scene",
    records_dir: Path | None = None,
) -> Calibration:
    """Feed a scene's frames one batch at a time through the incremental engine. With
    ``records_dir``, each batch's measurements are written there as ``batch-NNNNNN.npz``."""
    opt = options or EngineOptions()
    T_init = initial_poses(scene, prior)
    ids = scene.camera_ids
    engine = Engine(ids, [c.K for c in scene.cameras], ids.index(scene.reference), T_init, opt)
    if records_dir is not None:
        records_dir.mkdir(parents=True, exist_ok=True)
    records = []
    for f in range(len(scene.frames)):
        rec = engine.add_batch(batch_from_scene(scene, opt.solve, frames=[f]), t=scene.frames[f].t)
        records.append(rec)
        if records_dir is not None:
            (records_dir / f"batch-{rec.index:06d}.npz").write_bytes(rec.to_bytes())
    est = engine.estimate
    assert est is not None
    cams = {}
    for c, cid in enumerate(ids):
        rot, trans = est.sigmas(c)
        cams[cid] = CameraEstimate(
            T_ref_cam=est.T_ref_cam[c], sigma_rot_deg=rot, sigma_trans_m=trans, cov=est.cov[c]
        )
    stats = {
        "batches": len(records),
        "frames": len(scene.frames),
        "batch_seconds": list(engine.batch_seconds),
        "events": list(engine.events),
        "version": est.version,
        "epochs": {cid: est.epochs[c] for c, cid in enumerate(ids)},
        "points": [r.stats["points"] for r in records],
        "unconstrained": [r.stats["unconstrained"] for r in records],
        "seconds": float(sum(engine.batch_seconds)),
    }
    return Calibration(reference=scene.reference, cameras=cams, prior_source=prior, stats=stats)
