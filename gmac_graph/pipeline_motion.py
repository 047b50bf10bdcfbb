"""Scene in, calibration out for a moving rig (``rig_motion: "moving"``): the offline path behind
``gmac calibrate`` when the rig moved between frames (see :mod:`gmac_graph.solve.motion`).

The chosen prior runs on the first frame; cameras it places start there, the others from the
cameras' own motion (odometry, hand-eye, keypoints across time:
:func:`gmac_graph.solve.motion.initialize_motion`); the rig path starts from what every camera's
own odometry agrees on (the joint hand-eye). The calibration is the extrinsics; ``stats.rig_path``
holds ``T_rig0_rigt`` per frame.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gmac_graph.io.scene import Calibration, Scene, SceneError
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibration_from_result, initial_estimate, prior_stats
from gmac_graph.rig import batch_from_scene
from gmac_graph.solve.batch import SolveResult

if TYPE_CHECKING:  # imported where used: `gmac calibrate` of a still rig does not load them
    from gmac_graph.solve.motion import MotionSolveOptions
    from gmac_graph.solve.motion_stream import MotionStreamOptions

RIG_MOTIONS = ("auto", "still", "moving")


def rig_moves(scene: Scene, motion: str = "auto") -> bool:
    """Whether to calibrate ``scene`` as a moving rig: ``motion`` ``"moving"`` / ``"still"``, or
    ``"auto"``: the scene's ``rig_motion`` (still when absent)."""
    if motion not in RIG_MOTIONS:
        raise ValueError(f"motion: expected one of {list(RIG_MOTIONS)}, got {motion!r}")
    if motion == "auto":
        return scene.extra.get("rig_motion") == "moving"
    return motion == "moving"


def _check_moving(scene: Scene, least: int, what: str = "a moving rig") -> None:
    if len(scene.frames) < least:
        raise SceneError(f"frames: {what} needs at least {least} frames, got {len(scene.frames)}")
    for n, fr in enumerate(scene.frames):
        missing = [cid for cid in scene.camera_ids if cid not in fr.depths]
        if missing:
            raise SceneError(
                f"frames[{n}].depths: a moving rig needs every camera's depth, missing {missing}"
            )


def calibrate_moving_scene(
    scene: Scene,
    options: SolveOptions | None = None,
    prior: str = "features",
    checkpoint: Path | None = None,
    device: str = "cpu",
    motion_options: MotionSolveOptions | None = None,
) -> Calibration:
    """Calibrate a moving rig: one step per frame (see the module docstring)."""
    _check_moving(scene, 2)
    ids = scene.camera_ids
    from gmac_graph.solve.motion import MotionSolveOptions, initialize_motion, solve_motion_checked

    mopt = motion_options or MotionSolveOptions()
    if options is not None:
        mopt = replace(mopt, solve=options)
    steps = [batch_from_scene(scene, frames=[t]) for t in range(len(scene.frames))]
    est = initial_estimate(scene, steps[0], prior, checkpoint, device, mopt.solve.noise)
    ref = ids.index(scene.reference)
    given = [
        T if ok and c != ref else None
        for c, (T, ok) in enumerate(zip(est.T_ref_cam, est.placed, strict=True))
    ]
    # placements from the first step's images are checked against each camera's own motion
    E0, X0, init_stats = initialize_motion(steps, mopt, given, verify_given=prior != "scene")
    res = solve_motion_checked(steps, E0, X0, mopt)
    res.stats["prior"] = prior_stats(scene, prior, est)
    # cameras the first frame's prior could not place were placed from the motion: not unplaced
    res.stats["prior"]["placed_from_motion"] = res.stats["prior"].get("unplaced", [])
    res.stats["prior"]["unplaced"] = []
    res.stats["initialization"] = init_stats | {
        "T_ref_cam": {cid: T.tolist() for cid, T in zip(ids, E0, strict=True)}
    }
    result = SolveResult(T_ref_cam=res.T_ref_cam, cov=res.cov, stats=res.stats)
    calib = calibration_from_result(scene, result, prior)
    calib.stats["rig_path"] = [np.asarray(T).tolist() for T in res.T_world_rig]
    return calib


def calibrate_moving_stream(
    scene: Scene,
    options: SolveOptions | None = None,
    prior: str = "features",
    checkpoint: Path | None = None,
    device: str = "cpu",
    stream_options: MotionStreamOptions | None = None,
) -> Calibration:
    """Feed a moving rig's frames one step at a time through the stream
    (:mod:`gmac_graph.solve.motion_stream`), from the chosen prior on the first frame (cameras it
    does not place start from the motion at the bootstrap). The calibration is the last step's;
    ``stats`` holds per step its CPU seconds, points, unconstrained cameras and variables, as the
    still rig's stream holds per batch."""
    from gmac_graph.solve.motion_stream import MotionStream, MotionStreamOptions

    sopt = stream_options or MotionStreamOptions()
    if options is not None:
        sopt = replace(sopt, motion=replace(sopt.motion, solve=options))
    _check_moving(scene, sopt.bootstrap_steps, "a moving rig's stream (its bootstrap)")
    ids = scene.camera_ids
    ref = ids.index(scene.reference)
    first = batch_from_scene(scene, frames=[0])
    est = initial_estimate(scene, first, prior, checkpoint, device, sopt.motion.solve.noise)
    stream = MotionStream(
        ids, ref, est.T_ref_cam, sopt, placed=list(est.placed), verify_placed=prior != "scene"
    )
    points, unconstrained = [], []
    for t in range(len(scene.frames)):
        step = stream.add_step(first if t == 0 else batch_from_scene(scene, frames=[t]))
        points.append(step.stats.get("points", 0))
        status = step.camera_status
        unconstrained.append([cid for cid, st in status.items() if st.get("status") == "unconstrained"])
    res = stream.result()
    stats: dict[str, Any] = res.stats | {
        "batches": len(scene.frames),
        "batch_seconds": res.stats["step_seconds"],
        "events": [],
        "points": points,
        "unconstrained": unconstrained,
        "seconds": res.stats["cpu_seconds"],
        "rig_path": [np.asarray(T).tolist() for T in res.T_world_rig],
    }
    stats["prior"] = prior_stats(scene, prior, est)
    stats["prior"]["placed_from_motion"] = stats["prior"].get("unplaced", [])
    stats["prior"]["unplaced"] = []
    result = SolveResult(T_ref_cam=res.T_ref_cam, cov=res.cov, stats=stats)
    return calibration_from_result(scene, result, prior)
