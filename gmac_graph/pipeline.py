"""Scene in, calibration out: the offline path behind ``gmac calibrate``."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gtsam
import numpy as np

from gmac_graph.factors.depth_gain import gain_sigmas
from gmac_graph.geometry import pose_from_matrix
from gmac_graph.io.scene import Calibration, CameraEstimate, Frame, Scene
from gmac_graph.options import NoiseOptions, SolveOptions
from gmac_graph.priors import PRIOR_KINDS, PriorEstimate, make_prior, to_metric
from gmac_graph.rig import RigBatch, batch_from_scene, sigmas_from_cov, view_intrinsics
from gmac_graph.solve.batch import SolveResult, solve_batch
from gmac_graph.solve.status import published_status
from gmac_graph.solve.uncertainty import jackknife_covariance, psd_max

if TYPE_CHECKING:  # the stream engine is loaded only by the stream (gmac calibrate --stream)
    from gmac_graph.solve.engine import EngineOptions

PRIOR_SOURCES = PRIOR_KINDS


def initial_estimate(
    scene: Scene,
    batch: RigBatch,
    prior: str,
    checkpoint: Path | None = None,
    device: str = "cpu",
    noise: NoiseOptions | None = None,
) -> PriorEstimate:
    """The chosen provider's initial poses for ``batch`` (never the ground truth), brought to
    metric scale against sensor depth when the provider's scale is not metric."""
    provider = make_prior(prior, scene_priors=scene.priors, checkpoint=checkpoint, device=device)
    t0 = time.perf_counter()
    est = to_metric(provider.estimate(batch), batch, noise)
    est.stats["seconds_total"] = time.perf_counter() - t0
    return est


def initial_poses(scene: Scene, prior: str) -> list[np.ndarray]:
    """Initial ``T_ref_cam`` per camera from the chosen prior source (all of the scene's frames)."""
    return initial_estimate(scene, batch_from_scene(scene, SolveOptions()), prior).T_ref_cam


def prior_stats(scene: Scene, prior: str, est: PriorEstimate) -> dict[str, Any]:
    """What the calibration's ``stats.prior`` says about the initial poses."""
    ids = scene.camera_ids
    out: dict[str, Any] = {
        "source": prior,
        "metric": est.metric,
        "seconds": est.stats.get("seconds_total"),
        "unplaced": [cid for cid, ok in zip(ids, est.placed, strict=True) if not ok],
        "sigma_rot_deg": dict(zip(ids, est.sigma_rot_deg, strict=True)),
        "sigma_trans_m": dict(zip(ids, est.sigma_trans_m, strict=True)),
        "T_ref_cam": {cid: T.tolist() for cid, T in zip(ids, est.T_ref_cam, strict=True)},
    }
    for key in (
        "edges",
        "tried",
        "metric_scale",
        "kept_parameters",
        "total_parameters",
        "unplaced_reasons",
        "placed_by",
        "ambiguous",
        "cycle_dropped",
    ):
        if key in est.stats:
            out[key] = est.stats[key]
    return out


def camera_estimate(
    T: np.ndarray, cov: np.ndarray, gain: np.ndarray | None = None, gain_cov: np.ndarray | None = None
) -> CameraEstimate:
    """A camera's calibration entry: its pose with sigmas and, where estimated, its depth gain and
    offset with theirs (:mod:`gmac_graph.factors.depth_gain`)."""
    rot, trans = sigmas_from_cov(cov)
    est = CameraEstimate(T_ref_cam=T, sigma_rot_deg=rot, sigma_trans_m=trans, cov=cov)
    if gain is not None:
        s_g, s_o = gain_sigmas(gain_cov if gain_cov is not None else np.full((2, 2), np.nan))
        est.depth_gain, est.depth_offset_m = float(gain[0]), float(gain[1])
        est.sigma_depth_gain, est.sigma_depth_offset_m = s_g, s_o
    return est


def calibration_from_result(scene: Scene, result: SolveResult, prior_source: str) -> Calibration:
    cams = {}
    for c, (cid, T, cov) in enumerate(zip(scene.camera_ids, result.T_ref_cam, result.cov, strict=True)):
        gain = result.depth_gain[c] if result.depth_gain else None
        gain_cov = result.depth_gain_cov[c] if result.depth_gain_cov else None
        cams[cid] = camera_estimate(T, cov, gain, gain_cov)
    return Calibration(reference=scene.reference, cameras=cams, prior_source=prior_source, stats=result.stats)


def without_camera(scene: Scene, cid: str) -> Scene:
    """``scene`` without camera ``cid`` (its images, depths, prior and ground truth)."""
    frames = [
        Frame(
            t=f.t,
            images={c: im for c, im in f.images.items() if c != cid},
            depths={c: d for c, d in f.depths.items() if c != cid},
        )
        for f in scene.frames
    ]
    priors = {k: v for k, v in (scene.priors or {}).items() if k != cid}
    gt = None if scene.ground_truth is None else {k: v for k, v in scene.ground_truth.items() if k != cid}
    return replace(
        scene,
        cameras=[c for c in scene.cameras if c.id != cid],
        frames=frames,
        priors=priors or None,
        ground_truth=gt,
    )


def resolve_jackknife(
    scene: Scene, calib: Calibration, solve: Callable[[Scene], Calibration]
) -> dict[str, np.ndarray]:
    """Per non-reference camera the leave-one-camera-out jackknife covariance (6x6, the
    covariance's [rot, trans] tangent at its estimate) of its pose over full re-solves (``solve``)
    of ``scene`` without each other non-reference camera in turn: ``(m - 1) / m sum (x_d - mean)
    (x_d - mean)^T`` over its ``m`` deletions, ``x_d`` the re-solve's pose in the tangent of
    ``calib``'s. A re-solve that lands elsewhere once a camera is gone shows here whole (the
    linearized jackknife inside the solve sees one Gauss-Newton step from the solution only)."""
    ref = scene.reference
    others = [c for c in scene.camera_ids if c != ref]
    moved: dict[str, list[np.ndarray]] = {c: [] for c in others}
    for d in others:
        sub = solve(without_camera(scene, d))
        for c in others:
            if c != d and c in sub.cameras:
                P0 = pose_from_matrix(calib.cameras[c].T_ref_cam)
                P1 = pose_from_matrix(sub.cameras[c].T_ref_cam)
                moved[c].append(np.asarray(gtsam.Pose3.Logmap(P0.between(P1))))
    return {c: jackknife_covariance(xs) for c, xs in moved.items() if len(xs) >= 2}


def shares_an_error(calib: Calibration) -> bool:
    """Whether the images' verdict found the whole rig misregistered (``confounded`` in its
    cameras' evidence, :func:`gmac_graph.solve.status.camera_evidence`): an error the cameras
    share, which no covariance from the residuals shows."""
    status = calib.stats.get("camera_status") or {}
    return any(bool((entry.get("evidence") or {}).get("confounded")) for entry in status.values())


def jackknife_by_default(scene: Scene, calib: Calibration, opt: SolveOptions) -> bool:
    """Whether :func:`calibrate_scene`'s default publishes the jackknife for ``calib``: the rig
    shares an error (:func:`shares_an_error`) and has at most ``opt.jackknife_max_cameras``
    cameras."""
    return shares_an_error(calib) and len(scene.camera_ids) <= opt.jackknife_max_cameras


def apply_jackknife(scene: Scene, calib: Calibration, jack: dict[str, np.ndarray], opt: SolveOptions) -> None:
    """``calib``'s covariances raised to at least the jackknife's ``jack`` (:func:`resolve_jackknife`)
    in every direction, its sigmas and statuses again from them, and each camera's jackknife
    spread beside its sigma in ``stats.uncertainty.jackknife``."""
    spread: dict[str, dict[str, float]] = {}
    for cid, J in jack.items():
        cam = calib.cameras[cid]
        rot, trans = sigmas_from_cov(J)
        spread[cid] = {
            "rot_deg": rot,
            "trans_mm": 1000.0 * trans,
            "sigma_rot_deg_before": cam.sigma_rot_deg,
            "sigma_trans_mm_before": 1000.0 * cam.sigma_trans_m,
        }
        if np.all(np.isfinite(cam.cov)) and np.all(np.linalg.eigvalsh(cam.cov) > 0):
            cam.cov = psd_max(np.asarray(cam.cov), J)
            cam.sigma_rot_deg, cam.sigma_trans_m = sigmas_from_cov(cam.cov)
    unc = calib.stats.setdefault("uncertainty", {})
    unc["jackknife"] = spread
    unc["jackknife_model"] = "re-solves, each without one non-reference camera"
    ids = scene.camera_ids
    status = calib.stats.get("camera_status")
    if status:
        covs = [np.asarray(calib.cameras[c].cov) for c in ids]
        T = [calib.cameras[c].T_ref_cam for c in ids]
        calib.stats["camera_status"] = published_status(
            status, covs, T, ids, opt.weak_rot_deg, opt.weak_trans_m, opt.weak_published_sigmas
        )


def calibrate_scene(
    scene: Scene,
    options: SolveOptions | None = None,
    prior: str = "features",
    checkpoint: Path | None = None,
    device: str = "cpu",
    jackknife: bool | None = None,
) -> Calibration:
    """Batch-solve all of a scene's frames from the chosen prior (see :mod:`gmac_graph.priors`); a
    camera found inconsistent is re-solved from the features prior's placement too. With
    ``jackknife``, the scene is solved again without each non-reference camera in turn and every
    covariance is raised to at least that jackknife's (:func:`apply_jackknife`): one solve per
    camera more. ``None`` (the default) does so where the images' verdict finds the whole rig
    misregistered and the rig is small enough (:func:`jackknife_by_default`); ``False`` never."""
    opt = options or SolveOptions()
    if jackknife is not False:
        calib = calibrate_scene(scene, opt, prior, checkpoint, device, jackknife=False)
        auto = jackknife is None
        if auto and not jackknife_by_default(scene, calib, opt):
            return calib
        jack = resolve_jackknife(
            scene, calib, lambda sub: calibrate_scene(sub, opt, prior, checkpoint, device, jackknife=False)
        )
        apply_jackknife(scene, calib, jack, opt)
        calib.stats["uncertainty"]["jackknife_why"] = (
            "the rig's images are misregistered throughout (an error the cameras share)" if auto else "asked"
        )
        return calib
    batch = batch_from_scene(scene, opt)
    est = initial_estimate(scene, batch, prior, checkpoint, device, opt.noise)

    def alternatives() -> list[list[np.ndarray]]:
        """Where a camera ends inconsistent: the features prior's placement (unless it was the
        start), for the solve's escape (gmac_graph.solve.batch)."""
        if prior == "features":
            return []
        feat = make_prior("features").estimate(batch)
        # a camera the features prior could not place keeps the chosen prior's pose
        return [
            [T if ok else T0 for T, T0, ok in zip(feat.T_ref_cam, est.T_ref_cam, feat.placed, strict=True)]
        ]

    result = solve_batch(batch, est.T_ref_cam, opt, alternatives=alternatives)
    result.stats["prior"] = prior_stats(scene, prior, est)
    return calibration_from_result(scene, result, prior)


def calibrate_stream(
    scene: Scene,
    options: EngineOptions | None = None,
    prior: str = "features",
    records_dir: Path | None = None,
    checkpoint: Path | None = None,
    device: str = "cpu",
) -> Calibration:
    """Feed a scene's frames one batch at a time through the incremental engine, from the chosen
    prior on the first batch. With ``records_dir``, each batch's measurements are written there as
    ``batch-NNNNNN.npz``."""
    from gmac_graph.solve.engine import Engine, EngineOptions

    opt = options or EngineOptions()
    start = initial_estimate(scene, batch_from_scene(scene, opt.solve, frames=[0]), prior, checkpoint, device)
    T_init = start.T_ref_cam
    ids = scene.camera_ids
    relocalise = make_prior("features").estimate
    engine = Engine(ids, view_intrinsics(scene), ids.index(scene.reference), T_init, opt, relocalise)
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
        has_depth = any(cid in fr.depths for fr in scene.frames)
        gain = est.depth_gain[c] if est.depth_gain and has_depth else None
        gain_cov = est.depth_gain_cov[c] if est.depth_gain_cov and has_depth else None
        cams[cid] = camera_estimate(est.T_ref_cam[c], est.cov[c], gain, gain_cov)
    stats = {
        "batches": len(records),
        "frames": len(scene.frames),
        "batch_seconds": list(engine.batch_seconds),
        "events": list(engine.events),
        "version": est.version,
        "epochs": {cid: est.epochs[c] for c, cid in enumerate(ids)},
        "points": [r.stats["points"] for r in records],
        "unconstrained": [r.stats["unconstrained"] for r in records],
        "camera_status": engine.camera_status,
        "seconds": float(sum(engine.batch_seconds)),
        "prior": prior_stats(scene, prior, start),
    }
    return Calibration(reference=scene.reference, cameras=cams, prior_source=prior, stats=stats)
