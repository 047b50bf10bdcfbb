"""The batch solve on synthetic rigs: convergence, ablation switches, uncertainty, degenerate input."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from gmac_graph.io.scene import Scene
from gmac_graph.measure.metrics import pose_errors
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene
from gmac_graph.rig import batch_from_scene
from gmac_graph.solve.batch import solve_batch
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig


def errors(scene: Scene, poses: list[np.ndarray]):
    assert scene.ground_truth is not None
    return pose_errors(scene.ground_truth, dict(zip(scene.camera_ids, poses, strict=True)), scene.reference)


@pytest.fixture(scope="module", params=["inward", "bar", "outward"])
def rig(request) -> Scene:
    return make_rig(SyntheticOptions(kind=request.param, seed=11))


def test_converges_from_network_level_priors(rig: Scene):
    """Priors 1.1 deg / 50 mm off, structured-light depth noise: <= 0.1 deg and <= 5 mm."""
    assert rig.priors is not None
    opt = SolveOptions()
    res = solve_batch(batch_from_scene(rig, opt), [rig.priors[c] for c in rig.camera_ids], opt)
    e = errors(rig, res.T_ref_cam)
    assert e.mean_rot_deg <= 0.1, e
    assert e.mean_trans_mm <= 5.0, e
    assert np.allclose(res.T_ref_cam[0], np.eye(4), atol=1e-6)  # the reference holds the gauge
    # uncertainty: finite, positive, symmetric for every non-reference camera
    for c, cov in enumerate(res.cov):
        assert np.allclose(cov, cov.T, atol=1e-12)
        if c:
            assert np.all(np.linalg.eigvalsh(cov) > 0)
    before = res.stats["residual_medians_before"]["depth_m"]
    after = res.stats["residual_medians_after"]["depth_m"]
    assert after < 0.5 * before


def test_stays_at_the_truth_on_noise_free_data():
    scene = make_rig(
        SyntheticOptions(kind="bar", seed=3, depth_noise=False, prior_rot_deg=0.0, prior_trans_m=0.0)
    )
    opt = SolveOptions()
    res = solve_batch(batch_from_scene(scene, opt), [scene.ground_truth[c] for c in scene.camera_ids], opt)
    e = errors(scene, res.T_ref_cam)
    assert e.mean_rot_deg < 0.03 and e.mean_trans_mm < 1.0, e


def test_ablation_switches_drop_their_factors():
    scene = make_rig(SyntheticOptions(kind="inward", n_cameras=4, n_frames=1, seed=5))
    base = SolveOptions(schedule="fine")
    counts = {}
    for name, opt in {
        "full": base,
        "no_rc": dataclasses.replace(base, use_reprojection=False),
        "no_mc": dataclasses.replace(base, use_cycle=False),
        "no_kp": dataclasses.replace(base, use_keypoints=False),
    }.items():
        counts[name] = calibrate_scene(scene, opt, prior="scene").stats["factors"]
    assert counts["full"]["depth"] > 0 and counts["full"]["cycle"] > 0
    assert counts["no_rc"]["depth"] == 0 and counts["no_rc"]["cycle"] > 0
    assert counts["no_mc"]["cycle"] == 0 and counts["no_mc"]["depth"] > 0
    assert counts["no_kp"]["keypoint"] == 0


def test_more_frames_never_raise_the_uncertainty_and_the_floor_holds():
    """More frames add information, so no sigma grows much (the sandwich's scatter is measured
    again on each solve, so it may move a little); and the pairs' systematic error (what no
    residual shows) stays: sigmas do not shrink with the square root of the frames as independent
    noise would (to 0.58 of one frame's with three)."""
    one = make_rig(SyntheticOptions(kind="bar", n_frames=1, seed=8))
    three = make_rig(SyntheticOptions(kind="bar", n_frames=3, seed=8))
    s1 = calibrate_scene(one, SolveOptions(use_keypoints=False), prior="scene")
    s3 = calibrate_scene(three, SolveOptions(use_keypoints=False), prior="scene")
    for cid in one.camera_ids[1:]:
        assert s3.cameras[cid].sigma_trans_m <= 1.15 * s1.cameras[cid].sigma_trans_m
        assert s3.cameras[cid].sigma_rot_deg <= 1.15 * s1.cameras[cid].sigma_rot_deg
        assert s3.cameras[cid].sigma_rot_deg >= 0.7 * s1.cameras[cid].sigma_rot_deg
        assert s3.cameras[cid].sigma_rot_deg >= SolveOptions().noise.pair_bias_deg / 3


def test_camera_without_depth_or_overlap_stays_at_its_prior():
    scene = make_rig(SyntheticOptions(kind="bar", n_cameras=4, n_frames=1, seed=2))
    assert scene.priors is not None
    blind = scene.camera_ids[3]
    for fr in scene.frames:
        fr.depths.pop(blind)
        fr.images[blind] = np.zeros_like(fr.images[blind])  # nothing to match either
    cal = calibrate_scene(scene, SolveOptions(), prior="scene")
    assert blind in cal.stats["unconstrained"]
    np.testing.assert_allclose(cal.cameras[blind].T_ref_cam, scene.priors[blind], atol=1e-6)
    # its uncertainty is the prior's, far larger than a constrained camera's
    assert cal.cameras[blind].sigma_trans_m > 10 * cal.cameras[scene.camera_ids[1]].sigma_trans_m


@pytest.mark.parametrize("kind", ["inward", "bar", "outward"])
def test_converges_from_rough_priors(kind: str):
    """3 deg / 150 mm off: the keypoint pre-alignment and the coarse-to-fine schedule still land
    within the core's accuracy."""
    scene = make_rig(SyntheticOptions(kind=kind, seed=11, prior_rot_deg=3.0, prior_trans_m=0.15))
    assert scene.priors is not None
    res = solve_batch(batch_from_scene(scene, SolveOptions()), [scene.priors[c] for c in scene.camera_ids])
    assert res.stats["stages"][0] == "0 m/off"  # started with the keypoint pre-alignment
    e = errors(scene, res.T_ref_cam)
    assert e.mean_rot_deg <= 0.1 and e.mean_trans_mm <= 5.0, e


TUNED_SOLVE = """
import json
import numpy as np
from threadpoolctl import threadpool_info
import gmac_graph.solve.batch as batch
from gmac_graph.options import SolveOptions
from gmac_graph.rig import batch_from_scene
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

scene = make_rig(SyntheticOptions(kind="inward", n_cameras=3, n_frames=1, seed=5))
opt = SolveOptions(schedule="fine")
b = batch_from_scene(scene, opt)
T0 = [scene.priors[c] for c in scene.camera_ids]
tune = batch.tune_process
batch.tune_process = lambda: None  # the process as it was
plain = batch.solve_batch(b, T0, opt).T_ref_cam
untuned = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
batch.tune_process = tune
tuned = batch.solve_batch(b, T0, opt).T_ref_cam
threads = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
step = max(float(np.abs(a - c).max()) for a, c in zip(plain, tuned))
print(json.dumps({"untuned": untuned, "threads": threads, "step": step}))
"""


def test_a_solve_runs_blas_on_one_thread_with_the_same_result() -> None:
    """The solve sets one BLAS thread for its process (gmac_graph/solve/threads.py) and the poses
    are those of the process as it was, to rounding."""
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    r = subprocess.run(
        [sys.executable, "-c", TUNED_SOLVE], capture_output=True, text=True, timeout=600, env=env
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["untuned"] and out["threads"] and all(t == 1 for t in out["threads"]), out
    assert out["step"] < 1e-9, out


def test_a_pair_keeps_its_rows_only_while_its_pose_moves_unnoticeably() -> None:
    """Re-associating at the same poses keeps every pair's rows; moving one camera by 0.2 deg
    re-associates exactly the pairs it is in (the others keep theirs), at a new gate all of them."""
    from gmac_graph.geometry import matrix_from_pose, pose_from_matrix
    from gmac_graph.solve.batch import _Problem

    scene = make_rig(SyntheticOptions(kind="inward", seed=11, n_frames=1))
    assert scene.ground_truth is not None
    opt = dataclasses.replace(SolveOptions(), use_keypoints=False)
    batch = batch_from_scene(scene, opt)
    T = [scene.ground_truth[c] for c in scene.camera_ids]
    problem = _Problem(batch, opt, T, None)
    stage = opt.stages[-1]
    first = problem.associate(T, stage)
    again = problem.associate(T, stage)
    assert again.pairs == first.pairs and len(first.pairs) >= 6
    assert all(again.depth[p] is first.depth[p] for p in first.pairs)
    turn = pose_from_matrix(np.eye(4)).expmap(np.radians([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]))
    moved = list(T)
    moved[2] = T[2] @ matrix_from_pose(turn)
    after = problem.associate(moved, stage)
    for p in after.pairs:
        if p in first.depth:
            assert (after.depth[p] is first.depth[p]) == (2 not in p), p
    wider = problem.associate(T, dataclasses.replace(stage, gate_m=0.2))
    assert not any(wider.depth[p] is first.depth[p] for p in wider.pairs if p in first.depth)


def test_a_released_band_is_let_go_and_passed_again_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    """``Measured.release`` drops one band's images of every camera (the other band stays), the
    next use passes them again bitwise the same, and the batch solve frees the coarse band when
    its coarse stages are over and the fine one after its last association (its peak memory)."""
    from gmac_graph.solve.batch import _Problem

    scene = make_rig(SyntheticOptions(kind="inward", seed=11, n_frames=1))
    assert scene.ground_truth is not None
    opt = dataclasses.replace(SolveOptions(), use_keypoints=False)
    batch = batch_from_scene(scene, opt)
    T = [scene.ground_truth[c] for c in scene.camera_ids]
    m = _Problem(batch, opt, T, None).measured
    fine = [m.band("fine", c) for c in range(len(T))]
    coarse = [m.band("coarse", c) for c in range(len(T))]
    assert all(b is not None for b in fine + coarse)
    m.release("coarse")
    assert all(m.band("fine", c) is fine[c] for c in range(len(T)))  # kept
    again = [m.band("coarse", c) for c in range(len(T))]
    for a, b in zip(coarse, again, strict=True):
        assert a is not None and b is not None and a is not b
        assert a.value.tobytes() == b.value.tobytes()
    held = []
    real = _Problem.__init__

    def spy(self, *args, **kwargs):  # the solve's problem: what its bands hold at the end
        real(self, *args, **kwargs)
        held.append(self.measured._bands)

    monkeypatch.setattr(_Problem, "__init__", spy)
    res = solve_batch(batch, T, dataclasses.replace(opt, schedule="coarse"))
    assert res.stats["stages"][1].endswith("coarse") and res.stats["factors"]["photo"] > 0
    assert len(held) == 1 and not held[0]  # neither band is held once the solve is done


def test_keypoints_matched_in_threads_are_those_of_one_thread_and_fit_the_true_poses() -> None:
    """The keypoints' detection, matching and PnP in several threads give the same matches as in
    one, and PnP keeps matches that the true relative pose reprojects within about its 3 px
    threshold (plus the depth noise), in both directions."""
    from gmac_graph.geometry import invert, project
    from gmac_graph.measure.features import match_keypoints

    scene = make_rig(SyntheticOptions(kind="bar", seed=5, n_cameras=5))
    opt = SolveOptions()
    batch = batch_from_scene(scene, opt)
    args = (batch, opt.max_keypoints, opt.min_keypoint_matches, opt.noise)
    one = match_keypoints(*args, workers=1)
    assert len(one) >= 16  # most ordered pairs of a bar of 5
    for workers in (2, 3):
        many = match_keypoints(*args, workers=workers)
        assert sorted(many) == sorted(one)
        for key, kp in one.items():
            assert np.array_equal(many[key].X_i, kp.X_i) and np.array_equal(many[key].uv_j, kp.uv_j), key
    assert scene.ground_truth is not None
    T = [scene.ground_truth[c] for c in scene.camera_ids]
    for (i, j), kp in one.items():
        T_j_i = invert(T[j]) @ T[i]
        uv = project(batch.K[j], kp.X_i @ T_j_i[:3, :3].T + T_j_i[:3, 3])
        err = np.linalg.norm(uv - kp.uv_j, axis=1)
        assert np.median(err) < 1.5 and np.mean(err < 6.0) > 0.95, ((i, j), np.median(err))


def test_a_solve_in_threads_is_bitwise_the_solve_in_one() -> None:
    """``SolveOptions.workers`` runs the keypoints, the band-passes (beside the depth's
    association) and the images' evidence in threads: the poses, covariances and statuses are
    those of one thread, bit for bit."""
    scene = make_rig(SyntheticOptions(kind="inward", seed=12, n_cameras=5))
    one = calibrate_scene(scene, SolveOptions(seed=12, workers=1), prior="scene")
    two = calibrate_scene(scene, SolveOptions(seed=12, workers=2), prior="scene")
    for cid, est in one.cameras.items():
        assert np.array_equal(est.T_ref_cam, two.cameras[cid].T_ref_cam), cid
        assert np.array_equal(est.cov, two.cameras[cid].cov), cid
    assert one.stats["camera_status"] == two.stats["camera_status"]
