"""Moving rigs (issue 22): the generator's static room and rig path, and calibration from motion."""

from __future__ import annotations

import dataclasses
import json
import math
from functools import cache
from pathlib import Path

import gtsam
import numpy as np
import pytest

from gmac_graph.cli import main
from gmac_graph.factors.photo import PhotoMeasurement
from gmac_graph.factors.plane import PlaneMeasurement
from gmac_graph.geometry import FloatArray, invert, matrix_from_pose, rotation_error_deg, translation_error_mm
from gmac_graph.io.scene import SceneError, load_scene, write_scene
from gmac_graph.measure.odometry import Closure, _closure_factor, _motion_factor, hand_eye, rig_hand_eye
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene
from gmac_graph.pipeline_motion import rig_moves
from gmac_graph.rig import RigBatch, batch_from_scene, pose_key
from gmac_graph.solve.motion import (
    MotionSolveOptions,
    Views,
    camera_trajectory,
    initialize_motion,
    motion_evidence,
    motion_kind,
    rig_key,
    rig_row_factor,
    solve_motion,
    solve_motion_checked,
    view_batch,
)
from gmac_graph.solve.motion_stream import MotionStep, MotionStream, MotionStreamOptions
from gmac_graph.synthetic.generator import SyntheticOptions, depth_noise_sigma, make_rig
from gmac_graph.synthetic.motion import MotionOptions, MovingRig, _moving_setup, make_moving_rig
from tests.manifold import check_factor_jacobians

SMALL = {"width": 160, "height": 120}
SEEDS = (0, 1, 2)


@cache
def _rig(kind: str = "outward", path: str = "arc", seed: int = 0, n_steps: int = 10) -> MovingRig:
    return make_moving_rig(MotionOptions(kind=kind, path=path, seed=seed, n_steps=n_steps, **SMALL))  # type: ignore[arg-type]


def _world(rig: MovingRig, cam: str, t: int) -> FloatArray:
    gt = rig.scene.ground_truth
    assert gt is not None
    return rig.T_world_rig[t] @ gt[cam]


def _agreement(rig: MovingRig, a: tuple[str, int], b: tuple[str, int], stride: int = 2) -> float:
    """Share of camera a's valid pixels (at step a[1]) that land inside camera b's image (at step
    b[1]) on b's depth within 3 cm, under the ground truth."""
    scene = rig.scene
    K = scene.camera(a[0]).K
    da = scene.frames[a[1]].depths[a[0]][::stride, ::stride]
    db = scene.frames[b[1]].depths[b[0]]
    rows, cols = np.nonzero(da > 0)
    z = da[rows, cols]
    uv1 = np.stack([cols * stride, rows * stride, np.ones_like(cols)], axis=1).astype(np.float64)
    X = (uv1 @ np.linalg.inv(K).T) * z[:, None]
    T_b_a = invert(_world(rig, *b)) @ _world(rig, *a)
    p = X @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    front = p[:, 2] > 0.05
    uv = p[:, :2] / np.where(front, p[:, 2], 1.0)[:, None] * K[0, 0] + K[:2, 2]
    c, r = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    h, w = db.shape
    inside = front & (c >= 0) & (c < w) & (r >= 0) & (r < h)
    zb = np.zeros(len(z))
    zb[inside] = db[r[inside], c[inside]]
    ok = inside & (zb > 0) & (np.abs(zb - p[:, 2]) < 0.03)
    return float(ok.sum()) / max(len(z), 1)


@pytest.mark.parametrize("seed", SEEDS)
def test_outward_rig_never_shares_a_view_but_motion_links_it(seed: int) -> None:
    rig = _rig(seed=seed)
    ids = rig.scene.camera_ids
    assert len(rig.scene.frames) == 10 and len(ids) == 4
    # at one instant: nothing shared between any two cameras
    for t in (0, 5, 9):
        for a in ids:
            for b in ids:
                if a != b:
                    assert _agreement(rig, (a, t), (b, t)) < 0.01, (a, b, t)
    # the same camera one step later sees most of the same surfaces (a static room)
    for c in ids:
        assert _agreement(rig, (c, 3), (c, 4)) > 0.3
    # across time every camera is linked to its neighbour on the ring: the rig turns ~108 deg in
    # 9 steps, so c(k) at the last steps looks where c(k+1) looked at the first
    for k in range(4):
        a, b = ids[k], ids[(k + 1) % 4]
        best = max(_agreement(rig, (a, t), (b, t0)) for t in (7, 8, 9) for t0 in (0, 1))
        assert best > 0.05, (a, b, best)


@pytest.mark.parametrize("seed", SEEDS)
def test_rig_path_turns_and_moves_as_asked(seed: int) -> None:
    rig = _rig(seed=seed)
    T = rig.T_world_rig
    assert np.allclose(T[0], np.eye(4))
    steps = [invert(T[t]) @ T[t + 1] for t in range(9)]
    yaw = [rotation_error_deg(np.eye(4), s) for s in steps]
    assert min(yaw) >= 6.0 - 1e-6 and max(yaw) <= 18.0 + 1e-6
    assert abs(float(np.mean(yaw)) - 12.0) < 4.0
    assert np.std(yaw) > 0.5  # turns of different sizes (a constant turn is hand-eye degenerate)
    # the body moves 0.2 m per step; the reference camera sits off the body's centre, so its
    # own step differs by at most the turn times the ring radius (0.2 m)
    for s, y in zip(steps, yaw, strict=True):
        assert abs(np.linalg.norm(s[:3, 3]) - 0.2) <= 0.2 * math.radians(y) + 1e-6
    # every rotation is about the world vertical (planar motion): the same axis in the rig frame
    axes = []
    for s in steps:
        w, v = np.linalg.eig(s[:3, :3])
        axes.append(np.real(v[:, np.argmin(np.abs(w - 1.0))]))
    for ax in axes[1:]:
        assert abs(abs(float(ax @ axes[0])) - 1.0) < 1e-6


@pytest.mark.parametrize("seed", SEEDS)
def test_line_and_still_paths(seed: int) -> None:
    line = _rig(path="line", seed=seed, n_steps=4)
    steps = [invert(line.T_world_rig[t]) @ line.T_world_rig[t + 1] for t in range(3)]
    for s in steps:
        assert np.allclose(s[:3, :3], np.eye(3), atol=1e-9)
        assert abs(np.linalg.norm(s[:3, 3]) - 0.2) < 1e-9
        assert np.allclose(s[:3, 3], steps[0][:3, 3], atol=1e-9)  # one direction throughout
    still = _rig(path="still", seed=seed, n_steps=2)
    assert all(np.allclose(T, np.eye(4)) for T in still.T_world_rig)
    assert still.scene.extra["rig_motion"] == "still"
    # a still rig in a static room: the second capture repeats the first but for the depth noise
    f0, f1 = still.scene.frames
    assert np.array_equal(f0.images["c1"], f1.images["c1"])
    d0, d1 = f0.depths["c1"], f1.depths["c1"]
    both = (d0 > 0) & (d1 > 0)
    diff = np.abs(d0[both] - d1[both])
    sigma = depth_noise_sigma(d0[both])
    # two independent draws: |d0 - d1| has a median of 0.674 * sqrt(2) sigma
    assert 0.6 < float(np.median(diff / (math.sqrt(2.0) * sigma))) / 0.674 < 1.4


@pytest.mark.parametrize("seed", SEEDS)
def test_mixed_rig_overlaps_within_pairs_only(seed: int) -> None:
    rig = _rig(kind="mixed", seed=seed, n_steps=3)
    ids = rig.scene.camera_ids
    for t in range(3):
        assert _agreement(rig, (ids[0], t), (ids[1], t)) > 0.05
        assert _agreement(rig, (ids[2], t), (ids[3], t)) > 0.05
        for a, b in ((0, 2), (0, 3), (1, 2), (1, 3)):
            assert _agreement(rig, (ids[a], t), (ids[b], t)) < 0.01


def test_moving_scene_round_trip(tmp_path: Path) -> None:
    root = tmp_path
    rig = _rig(n_steps=3)
    write_scene(rig.scene, root / "s")
    back = load_scene(root / "s")
    assert back.extra["rig_motion"] == "moving"
    assert np.allclose(np.array(back.extra["ground_truth_rig"]), np.array(rig.T_world_rig), atol=1e-12)
    assert len(back.frames) == 3
    doc = json.loads((root / "s" / "scene.json").read_text())
    doc["rig_motion"] = "driving"
    (root / "s" / "scene.json").write_text(json.dumps(doc))
    with pytest.raises(SceneError, match="rig_motion: expected one of"):
        load_scene(root / "s")
    doc["rig_motion"] = "moving"
    doc["ground_truth_rig"] = doc["ground_truth_rig"][:2]
    (root / "s" / "scene.json").write_text(json.dumps(doc))
    with pytest.raises(SceneError, match="ground_truth_rig: expected one 4x4 matrix per frame"):
        load_scene(root / "s")


def test_bad_motion_options() -> None:
    with pytest.raises(ValueError, match="path: expected one of"):
        make_moving_rig(MotionOptions(path="circle", **SMALL))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kind: expected one of"):
        make_moving_rig(MotionOptions(kind="inward", **SMALL))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_steps"):
        make_moving_rig(MotionOptions(n_steps=0, **SMALL))


# --------------------------------------------------------------------------------------------
# the factor on (rig pose, extrinsics)


def _random_pose(rng: np.random.Generator, rot: float = 0.3, trans: float = 0.5) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, rot, 3)), rng.normal(0, trans, 3))


@pytest.mark.parametrize("grouped", [False, True])
@pytest.mark.parametrize("kind", ["depth", "photo"])
def test_rig_row_factor_jacobians_against_central_differences(kind: str, grouped: bool) -> None:
    """Rows interleaved by source (gathered by index) and grouped by source, as the association
    lays them out (taken as slices and runs)."""
    rng = np.random.default_rng(7)
    views = Views(n_cameras=3, n_steps=3, reference=0)
    # the target (step 1, camera 0); sources share its rig pose, its camera, or neither
    target, sources = views.view(1, 0), [views.view(1, 2), views.view(2, 0), views.view(0, 1)]
    N = 12
    K = np.array([[200.0, 0.0, 80.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]])
    common = dict(
        X=rng.normal(0, 0.3, (N, 3)) + np.array([0.0, 0.0, 2.0]),
        source=np.sort(np.arange(N) % 3) if grouped else np.arange(N) % 3,
        uv0=rng.uniform(20, 140, (N, 2)),
        grad=rng.normal(0, 0.01, (N, 2)),
        inv_sigma=rng.uniform(50, 200, N),
        K_j=K,
    )
    m = (
        PlaneMeasurement(z0=rng.uniform(1.5, 2.5, N), **common)
        if kind == "depth"
        else PhotoMeasurement(d0=rng.normal(0, 0.1, N), **common)
    )
    factor = rig_row_factor(views, kind, target, sources, m, gtsam.noiseModel.Unit.Create(N))
    keys = list(factor.keys())
    assert sorted(keys) == sorted({rig_key(0), rig_key(1), rig_key(2), pose_key(0), pose_key(1), pose_key(2)})
    poses = [_random_pose(rng, 0.1, 0.1) for _ in keys]
    J = check_factor_jacobians(factor, keys, poses, rtol=1e-4, atol=1e-5)
    assert all(np.abs(j).max() > 0 for j in J)  # every variable moves the residual


def test_motion_factor_jacobians_against_central_differences() -> None:
    rng = np.random.default_rng(11)
    keys = [int(gtsam.symbol("x", 1)), int(gtsam.symbol("x", 2)), int(gtsam.symbol("e", 1))]
    B = _random_pose(rng, 0.2, 0.3)
    factor = _motion_factor(*keys, B, gtsam.noiseModel.Unit.Create(6))
    poses = [_random_pose(rng, 0.3, 0.5) for _ in keys]
    J = check_factor_jacobians(factor, keys, poses, rtol=1e-4, atol=1e-5)
    assert all(np.abs(j).max() > 0 for j in J)


def test_closure_factor_jacobians_against_central_differences() -> None:
    rng = np.random.default_rng(12)
    x1, x2, e1, e2 = (int(gtsam.symbol(ch, k)) for ch, k in (("x", 1), ("x", 4), ("e", 1), ("e", 2)))
    T_ab = _random_pose(rng, 0.3, 0.4)
    unit = gtsam.noiseModel.Unit.Create(6)
    # both extrinsics solved
    factor = _closure_factor((x1, e1, gtsam.Pose3()), (x2, e2, gtsam.Pose3()), T_ab, unit)
    keys = [x1, e1, x2, e2]
    assert list(factor.keys()) == keys
    J = check_factor_jacobians(
        factor, keys, [_random_pose(rng, 0.3, 0.5) for _ in keys], rtol=1e-4, atol=1e-5
    )
    assert all(np.abs(j).max() > 0 for j in J)
    # the first view's extrinsics held (the reference, or a camera placed by the prior)
    held = _random_pose(rng, 0.5, 0.3)
    factor = _closure_factor((x1, None, held), (x2, e2, gtsam.Pose3()), T_ab, unit)
    keys = [x1, x2, e2]
    assert list(factor.keys()) == keys
    poses = [_random_pose(rng, 0.3, 0.5) for _ in keys]
    J = check_factor_jacobians(factor, keys, poses, rtol=1e-4, atol=1e-5)
    assert all(np.abs(j).max() > 0 for j in J)
    # at the truth the residual is zero
    values = gtsam.Values()
    for k, p in zip(keys, poses, strict=True):
        values.insert(k, p)
    exact = held.inverse().compose(poses[0].inverse()).compose(poses[1]).compose(poses[2])
    exact_factor = _closure_factor((x1, None, held), (x2, e2, gtsam.Pose3()), exact, unit)
    assert np.abs(np.asarray(exact_factor.unwhitenedError(values))).max() < 1e-9


# --------------------------------------------------------------------------------------------
# motion classes and hand-eye on exact motions


def _steps_of(rig: MovingRig) -> list[RigBatch]:
    return [batch_from_scene(rig.scene, frames=[t]) for t in range(len(rig.scene.frames))]


@pytest.mark.parametrize("seed", SEEDS)
def test_motion_kind_names_the_hand_eye_cases(seed: int) -> None:
    opts = MotionOptions(seed=seed, n_steps=6, width=160, height=120)
    arc = _moving_setup(opts)[1]
    line = _moving_setup(dataclasses.replace(opts, path="line"))[1]
    still = _moving_setup(dataclasses.replace(opts, path="still"))[1]
    wobble = _moving_setup(dataclasses.replace(opts, wobble_deg=4.0))[1]
    assert motion_kind(arc)["kind"] == "rotation about one axis"
    k_line = motion_kind(line)
    assert k_line["kind"] == "translation only" and k_line["line"]
    assert motion_kind(still)["kind"] == "still"
    assert motion_kind(wobble)["kind"] == "general"


@pytest.mark.parametrize("seed", SEEDS)
def test_hand_eye_recovers_extrinsics_from_exact_motion(seed: int) -> None:
    rng = np.random.default_rng(seed)
    E = matrix_from_pose(_random_pose(rng, 1.0, 0.2))
    opts = MotionOptions(seed=seed, n_steps=8, width=160, height=120)
    # general motion (turns about different axes): everything observed
    X = [np.eye(4)] + [matrix_from_pose(_random_pose(rng, 0.4, 0.5)) for _ in range(5)]
    P = [invert(E) @ Xt @ E for Xt in X]
    he = hand_eye(X, P)
    assert he.planar_axis is None
    assert rotation_error_deg(E, he.T_ref_cam) < 1e-6 and translation_error_mm(E, he.T_ref_cam) < 1e-6
    # planar motion: the rotation and the translation across the axis; along it 0 (unobserved)
    X = _moving_setup(opts)[1]
    P = [invert(E) @ Xt @ E for Xt in X]
    he = hand_eye(X, P)
    assert he.planar_axis is not None
    k = he.planar_axis
    assert rotation_error_deg(E, he.T_ref_cam) < 1e-6
    d = E[:3, 3] - he.T_ref_cam[:3, 3]
    assert np.linalg.norm(d - (d @ k) * k) < 1e-9
    assert abs(he.T_ref_cam[:3, 3] @ k) < 1e-9
    with pytest.raises(ValueError, match="did not rotate"):
        line = _moving_setup(dataclasses.replace(opts, path="line"))[1]
        hand_eye(line, [invert(E) @ Xt @ E for Xt in line])


def _noisy(P: list[FloatArray], rng: np.random.Generator, rot_deg: float, trans_m: float) -> list[FloatArray]:
    """``P`` (poses relative to step 0) with every step's motion perturbed: odometry noise."""
    out = [np.eye(4)]
    for t in range(1, len(P)):
        D = invert(P[t - 1]) @ P[t]
        N = matrix_from_pose(_random_pose(rng, np.radians(rot_deg), trans_m))
        out.append(out[-1] @ D @ N)
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_rig_hand_eye_outvotes_a_poor_step_of_one_camera(seed: int) -> None:
    """The joint hand-eye of every camera's odometry (the rig path free) against the per-camera one
    (the rig path from the reference's odometry alone): planar motion of the benchmark's path,
    every camera's odometry 0.05 deg / 2 mm off per step, one step of camera 2 1 deg / 60 mm off
    and one of the reference 0.5 deg / 30 mm off. Camera 2's per-camera hand-eye is off by more
    than the start bound (1 deg / 30 mm across the axis; measured 1.4-18 deg / 42-232 mm); the
    joint one places every camera within 2 deg / 30 mm (the rotation about the axis rests on the
    translations, 0.2-1.9 deg off at this noise on seeds 0-5) and names the poor steps."""
    rng = np.random.default_rng(100 + seed)
    opts = MotionOptions(seed=seed, n_steps=10, width=160, height=120)
    _, X_true, T_body_cam, _ = _moving_setup(opts)
    E_true = [invert(T_body_cam[0]) @ T for T in T_body_cam]
    P = [_noisy([invert(E) @ Xt @ E for Xt in X_true], rng, 0.05, 0.002) for E in E_true]
    for c, t, rot, trans in ((2, 4, 1.0, 0.06), (0, 7, 0.5, 0.03)):
        steps = [invert(P[c][k - 1]) @ P[c][k] for k in range(1, len(P[c]))]
        bad = gtsam.Pose3(gtsam.Rot3.Yaw(np.radians(rot)), np.array([trans, 0.0, 0.0]))
        steps[t - 1] = steps[t - 1] @ matrix_from_pose(bad)
        P[c] = [np.eye(4)]
        for D in steps:
            P[c].append(P[c][-1] @ D)
    alone = {c: hand_eye(P[0], P[c]) for c in (1, 2, 3)}
    joint = rig_hand_eye(dict(enumerate(P)), 0, {c: he.T_ref_cam for c, he in alone.items()})

    def across(E: FloatArray, c: int) -> tuple[float, float]:
        k = alone[c].planar_axis
        assert k is not None
        d = E[:3, 3] - E_true[c][:3, 3]
        return rotation_error_deg(E_true[c], E), 1e3 * float(np.linalg.norm(d - (d @ k) * k))

    before = across(alone[2].T_ref_cam, 2)
    assert before[0] > 1.0 or before[1] > 30.0, before
    for c in (1, 2, 3):
        rot, trans = across(joint.T_ref_cam[c], c)
        assert rot < 2.0 and trans < 30.0, (c, rot, trans, before)
    assert 4 in joint.stats["2"]["downweighted_steps"]
    assert 7 in joint.stats["0"]["downweighted_steps"]
    path = max(translation_error_mm(a, b) for a, b in zip(X_true, joint.T_rig0_rigt, strict=True))
    assert path < 30.0, path


@pytest.mark.parametrize("seed", SEEDS)
def test_rig_hand_eye_loop_closures_tie_the_drift(seed: int) -> None:
    """Odometry that drifts (every step of every camera 0.1 deg / 4 mm off in the same sense, as
    a biased odometry does) leaves the joint hand-eye's rig path off by about the drift; each
    neighbouring pair of cameras registered across time (the views of camera c at step t and of
    camera d at step u, 3-7 steps apart, exactly) ties it: the rig path and every extrinsic end
    closer, the translation along the rotation axis included (which the odometry alone cannot
    see), and with no closure the result is the joint hand-eye's own."""
    rng = np.random.default_rng(200 + seed)
    opts = MotionOptions(seed=seed, n_steps=10, width=160, height=120)
    _, X_true, T_body_cam, _ = _moving_setup(opts)
    E_true = [invert(T_body_cam[0]) @ T for T in T_body_cam]
    bias = matrix_from_pose(gtsam.Pose3(gtsam.Rot3.Yaw(np.radians(0.1)), np.array([0.004, 0.0, 0.002])))
    P = []
    for E in E_true:
        exact = [invert(E) @ Xt @ E for Xt in X_true]
        path = [np.eye(4)]
        for t in range(1, len(exact)):
            noise = matrix_from_pose(_random_pose(rng, np.radians(0.02), 0.001))
            path.append(path[-1] @ invert(exact[t - 1]) @ exact[t] @ bias @ noise)
        P.append(path)
    start = {c: E_true[c] @ matrix_from_pose(_random_pose(rng, np.radians(0.5), 0.03)) for c in (1, 2, 3)}
    closures = [
        Closure(d, u, c, t, invert(X_true[u] @ E_true[d]) @ X_true[t] @ E_true[c])
        for d, c in ((0, 1), (1, 2), (2, 3), (3, 0))
        for u, t in ((0, 7), (2, 9), (1, 4))
    ]
    plain = rig_hand_eye(dict(enumerate(P)), 0, start)
    none = rig_hand_eye(dict(enumerate(P)), 0, start, closures=[])
    tied = rig_hand_eye(dict(enumerate(P)), 0, start, closures=closures)
    assert tied.closures == len(closures) and plain.closures == 0
    for c in (1, 2, 3):
        np.testing.assert_allclose(none.T_ref_cam[c], plain.T_ref_cam[c])

    def path_error(X: list[FloatArray]) -> float:
        return max(translation_error_mm(a, b) for a, b in zip(X_true, X, strict=True))

    assert path_error(plain.T_rig0_rigt) > 20.0, path_error(plain.T_rig0_rigt)
    assert path_error(tied.T_rig0_rigt) < 0.5 * path_error(plain.T_rig0_rigt)
    for c in (1, 2, 3):
        assert translation_error_mm(E_true[c], tied.T_ref_cam[c]) < 10.0, c
        assert translation_error_mm(E_true[c], tied.T_ref_cam[c]) < translation_error_mm(
            E_true[c], plain.T_ref_cam[c]
        )


# --------------------------------------------------------------------------------------------
# the solve


def _errors(rig: MovingRig, E: list[FloatArray]) -> FloatArray:
    gt = rig.scene.ground_truth
    assert gt is not None
    ids = rig.scene.camera_ids
    return np.array(
        [[rotation_error_deg(gt[c], E[n]), translation_error_mm(gt[c], E[n])] for n, c in enumerate(ids) if n]
    )


@pytest.mark.parametrize("seed", (0, 1))
def test_outward_rig_calibrated_from_motion_from_priors(seed: int) -> None:
    rig = _rig(seed=seed)
    steps = _steps_of(rig)
    assert rig.scene.priors is not None
    E0 = [rig.scene.priors[c] for c in rig.scene.camera_ids]
    X0, _ = camera_trajectory(steps, 0)
    res = solve_motion(steps, E0, X0)
    err = _errors(rig, res.T_ref_cam)
    prior_err = _errors(rig, E0)
    assert np.allclose(prior_err[:, 0], 1.1) and np.allclose(prior_err[:, 1], 50.0)
    # at 160x120 (a quarter of the benchmark's pixels) the mean is well under the prior's tenth
    assert err[:, 0].mean() < 0.2 and err[:, 1].mean() < 5.0, err
    assert err[:, 0].max() < 0.4 and err[:, 1].max() < 10.0, err
    for cid in rig.scene.camera_ids[1:]:
        st = res.stats["camera_status"][cid]
        assert st["status"] == "ok", st
        assert st["linked_by"] == "overlap"  # across time: no two cameras overlap at one instant
    assert res.stats["motion"]["kind"] == "rotation about one axis"
    path_err = max(translation_error_mm(a, b) for a, b in zip(rig.T_world_rig, res.T_world_rig, strict=True))
    assert path_err < 20.0


def test_straight_line_names_the_unobserved_directions() -> None:
    rig = _rig(path="line", seed=0, n_steps=6)
    steps = _steps_of(rig)
    assert rig.scene.priors is not None
    E0 = [rig.scene.priors[c] for c in rig.scene.camera_ids]
    X0, _ = camera_trajectory(steps, 0)
    res = solve_motion(steps, E0, X0)
    travel = rig.T_world_rig[-1][:3, 3] / np.linalg.norm(rig.T_world_rig[-1][:3, 3])  # rig frame at step 0
    assert res.stats["motion"]["kind"] == "translation only"
    assert res.stats["unconstrained"] == rig.scene.camera_ids[1:]
    for n, cid in enumerate(rig.scene.camera_ids[1:], start=1):
        st = res.stats["camera_status"][cid]
        kinds = [u["kind"] for u in st["unobserved"]]
        assert kinds.count("translation") == 3, st["unobserved"]
        rot = [np.asarray(u["axis"]) for u in st["unobserved"] if u["kind"] == "rotation"]
        assert len(rot) == 1 and abs(float(rot[0] @ travel)) > 0.98  # about the direction of travel
        assert "translation only" in st["reason"] and "turn the rig" in st["advice"]
        # what the data cannot see stays at the start rather than drifting
        assert translation_error_mm(E0[n], res.T_ref_cam[n]) < 5.0


# --------------------------------------------------------------------------------------------
# gmac calibrate


def test_cli_straight_line_exits_3_naming_each_camera(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = _rig(path="line", seed=1, n_steps=5)
    write_scene(rig.scene, tmp_path / "s")
    out = tmp_path / "calib.json"
    assert main(["calibrate", str(tmp_path / "s"), "--prior", "scene", "--out", str(out)]) == 3
    err = capsys.readouterr().err
    for cid in rig.scene.camera_ids[1:]:
        line = next(ln for ln in err.splitlines() if f"camera {cid}: unconstrained" in ln)
        assert "translation only" in line and "translation along" in line and "rotation about" in line
    doc = json.loads(out.read_text())
    assert doc["format"] == "gmac-calibration/1" and len(doc["stats"]["rig_path"]) == 5
    assert doc["stats"]["motion"]["kind"] == "translation only"


def test_cli_moving_rig_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = _rig(n_steps=3)
    write_scene(rig.scene, tmp_path / "s")
    assert main(["calibrate", str(tmp_path / "s"), "--stream"]) == 2
    err = capsys.readouterr().err
    assert "frames: a moving rig's stream (its bootstrap) needs at least 6 frames, got 3" in err
    one = tmp_path / "one"
    write_scene(dataclasses.replace(rig.scene, frames=rig.scene.frames[:1], extra={}), one)
    assert main(["calibrate", str(one), "--motion", "moving"]) == 2
    assert "frames: a moving rig needs at least 2 frames, got 1" in capsys.readouterr().err
    assert rig_moves(rig.scene) and rig_moves(rig.scene, "auto") and not rig_moves(rig.scene, "still")
    with pytest.raises(ValueError, match="motion: expected one of"):
        rig_moves(rig.scene, "sideways")


def test_still_rig_with_overlap_calibrates_as_today(tmp_path: Path) -> None:
    """A scene that says ``rig_motion: "still"`` (or nothing) takes today's path, bit for bit."""
    scene = make_rig(SyntheticOptions(width=160, height=120, fx=130.0, n_cameras=3, n_frames=1, seed=3))
    scene.extra["rig_motion"] = "still"
    write_scene(scene, tmp_path / "s")
    assert load_scene(tmp_path / "s").extra["rig_motion"] == "still"
    out = tmp_path / "c.json"
    main(["calibrate", str(tmp_path / "s"), "--prior", "scene", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert "rig_path" not in doc["stats"]
    # today's solve on the same (written, so millimetre-quantized) scene, without the field
    loaded = load_scene(tmp_path / "s")
    loaded.extra.pop("rig_motion")
    again = calibrate_scene(loaded, SolveOptions(), "scene")
    for cid, est in again.cameras.items():
        assert np.array_equal(np.array(doc["cameras"][cid]["T_ref_cam"]), est.T_ref_cam)


def test_start_from_motion_places_the_camera_of_poor_odometry() -> None:
    """Seed 102 of the benchmark (320x240), no priors: c2's own odometry is poor (one step about
    1 deg / 50 mm off after its refinement) and no keypoint pair across time registered from its
    per-camera hand-eye start, which was 7.8 deg / 135 mm off and ended 239 mm off. The joint
    hand-eye (the rig path from all four cameras' odometry, the poor step outvoted) starts every
    camera within the issue's start bound of 1 deg / 30 mm (measured: c1 0.35 deg / 17 mm, c2
    0.31 deg / 8 mm, c3 0.16 deg / 6 mm)."""
    rig = make_moving_rig(MotionOptions(seed=102, width=320, height=240))
    steps = _steps_of(rig)
    E, X, stats = initialize_motion(steps)
    err = _errors(rig, E)
    assert err[:, 0].max() < 1.0 and err[:, 1].max() < 30.0, (err, stats["hand_eye"])
    path = max(translation_error_mm(a, b) for a, b in zip(rig.T_world_rig, X, strict=True))
    assert path < 30.0, path
    assert set(stats["rig_hand_eye"]) == set(rig.scene.camera_ids)


def test_start_from_motion_refines_the_keypoint_estimate_beside_a_hand_eye_just_ahead() -> None:
    """Held-out seed 141 (320x240), no priors: c1's hand-eye agrees on a few more points (1,016)
    than its best keypoint estimate across time (937) but is 1.38 deg off, and its refinement on
    the first candidate pair does not improve it. The keypoint estimates refined on their own pairs
    beside it agree more and one of them is kept: every camera starts within 1 deg / 30 mm
    (measured: c1 0.66 deg / 13.1 mm with the one best keypoint estimate refined; 0.05-0.1 deg /
    2-8 mm since every estimate is refined and the loop closures tie the rig path)."""
    rig = make_moving_rig(MotionOptions(seed=141, width=320, height=240))
    E, _X, stats = initialize_motion(_steps_of(rig))
    err = _errors(rig, E)
    assert err[:, 0].max() < 1.0 and err[:, 1].max() < 30.0, (err, stats["hand_eye"])
    assert stats["hand_eye"]["c1"]["placed_by"].startswith("keypoints across time"), stats["hand_eye"]["c1"]


@pytest.mark.parametrize("seed", (125, 144))
def test_start_from_motion_closes_the_loop_of_the_ring(seed: int) -> None:
    """Held-out seeds (320x240), no priors: each camera's cross-time alignments share the
    odometry's drift over the steps between the two views (125: every alignment of c1 16-25 mm
    off, placed 39 mm off), and a ring placed camera by camera accumulates it (144: c3 from c0,
    c2 from c3, c1 from c2, 47 mm off). The alignments as loop closures, and one more closing the
    ring (c1 with c0), tie the rig path: every camera within 1 deg / 30 mm (measured 2-11 mm)."""
    rig = make_moving_rig(MotionOptions(seed=seed, width=320, height=240))
    E, X, stats = initialize_motion(_steps_of(rig))
    err = _errors(rig, E)
    assert err[:, 0].max() < 1.0 and err[:, 1].max() < 30.0, (err, stats["loop_closure"])
    loop = stats["loop_closure"]
    assert loop["closures"] >= 6 and loop["closing_pairs"] >= 1, loop
    path = max(translation_error_mm(a, b) for a, b in zip(rig.T_world_rig, X, strict=True))
    assert path < 15.0, path


def test_a_placement_the_motion_contradicts_is_placed_from_the_motion() -> None:
    """A first-step prior that registered a wall to the opposite one (held-out seed 177's features
    prior put c2, which faces away from c0, beside it looking the same way: 180 deg off) is
    contradicted by c2's own motion (its translation residual metres, against millimetres for a
    right placement): with ``verify_given`` it is placed from the motion instead, within the start
    bound; without, it is kept; a right placement (c1 from the truth) is kept either way."""
    rig = _rig(seed=1)
    gt = rig.scene.ground_truth
    assert gt is not None
    steps = _steps_of(rig)
    flipped = gt["c2"] @ matrix_from_pose(gtsam.Pose3(gtsam.Rot3.Yaw(np.pi), np.zeros(3)))
    given = [None, gt["c1"], flipped, None]
    E, _X, stats = initialize_motion(steps, E_given=given, verify_given=True)
    assert list(stats["rejected_given"]) == ["c2"], stats["rejected_given"]
    assert stats["rejected_given"]["c2"]["trans_residual_m"] > 0.3
    err = _errors(rig, E)
    assert err[:, 0].max() < 1.0 and err[:, 1].max() < 30.0, err
    np.testing.assert_allclose(E[1], gt["c1"])
    E_kept, _X, stats = initialize_motion(steps, E_given=given)
    assert stats["rejected_given"] == {}
    np.testing.assert_allclose(E_kept[2], flipped)


# --------------------------------------------------------------------------------------------
# the images' verdict across time (a wrong basin named, and left)


def _shifted(T: FloatArray, rot_deg: float, trans_m: FloatArray) -> FloatArray:
    out = T @ matrix_from_pose(gtsam.Pose3(gtsam.Rot3.Expmap(np.radians([0.0, rot_deg, 0.0])), trans_m))
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_motion_evidence_names_the_camera_in_a_wrong_basin(seed: int) -> None:
    """At the truth every camera's cross-time pairs agree; with one camera slid 30 mm and turned
    1 deg (what a wrong basin looks like: its depth still lands on the room's planes) its images
    land pixels off and it alone is ``inconsistent``."""
    rig = _rig(seed=seed)
    gt = rig.scene.ground_truth
    assert gt is not None
    ids = rig.scene.camera_ids
    batch, views = view_batch(_steps_of(rig))
    pairs = {(a, b) for a in range(40) for b in range(40) if a != b and views.cam(a) != views.cam(b)}
    E = [gt[c] for c in ids]
    ev, counts = motion_evidence(batch, views, views.poses(rig.T_world_rig, E), pairs, ids)
    assert not any(ev[c]["inconsistent"] for c in range(4)), ev
    assert sum(v["view_pairs"] for v in counts.values()) >= 20
    assert sum(v["misregistered"] for v in counts.values()) <= 0.1 * sum(
        v["view_pairs"] for v in counts.values()
    )
    bad = 1 + seed % 3
    E[bad] = _shifted(E[bad], 1.0, np.array([0.03, 0.0, 0.0]))
    ev, _ = motion_evidence(batch, views, views.poses(rig.T_world_rig, E), pairs, ids)
    assert [c for c in range(4) if ev[c]["inconsistent"]] == [bad], ev
    assert ev[bad]["agreement"] < 0.6 * ev[bad]["rig_agreement"]


@pytest.mark.parametrize("seed", (0, 1))
def test_a_camera_started_far_off_is_named_and_brought_back(seed: int) -> None:
    """Camera c2 starts 25 cm off (what a poor odometry's hand-eye gives: seed 102 of the
    benchmark): the first solve ends in a wrong basin that drags its neighbours, whose own
    cross-time pairs still agree. The images name a camera inconsistent; the escape solves the
    rig without it (and without any camera found inconsistent then), holds the rest and
    re-solves it, and keeps that only because its images agree: every camera right and ``ok``.
    The batch solve's trust region (``step_scale`` 1) is what leaves the first solve in the wrong
    basin here; with the moving-rig solve's default (3x) the first solve may already reach the
    right one, and the result must be right either way."""
    rig = _rig(seed=seed)
    steps = _steps_of(rig)
    gt, priors = rig.scene.ground_truth, rig.scene.priors
    assert gt is not None and priors is not None
    ids = rig.scene.camera_ids
    E0 = [priors[c] for c in ids]
    E0[2] = _shifted(gt["c2"], 0.4, np.array([0.24, 0.0, 0.08]))
    assert translation_error_mm(gt["c2"], E0[2]) > 240.0
    X0, _ = camera_trajectory(steps, 0)
    default = solve_motion_checked(steps, E0, X0)
    err = _errors(rig, default.T_ref_cam)
    assert err[:, 0].max() < 0.4 and err[:, 1].max() < 10.0, err
    assert all(default.stats["camera_status"][c]["status"] == "ok" for c in ids[1:])
    res = solve_motion_checked(steps, E0, X0, MotionSolveOptions(step_scale=1.0))
    esc = res.stats["escape"]
    assert esc["inconsistent"] and esc["escaped"], esc
    err = _errors(rig, res.T_ref_cam)
    assert err[:, 0].max() < 0.4 and err[:, 1].max() < 10.0, err
    assert all(res.stats["camera_status"][c]["status"] == "ok" for c in ids[1:])
    assert res.stats["inconsistent"] == []


# --------------------------------------------------------------------------------------------
# the stream (a window of rig poses, older ones marginalised)


def _stream(rig: MovingRig, options: MotionStreamOptions) -> tuple[MotionStream, list[MotionStep]]:
    scene = rig.scene
    assert scene.priors is not None
    ids = scene.camera_ids
    stream = MotionStream(ids, 0, [scene.priors[c] for c in ids], options)
    out = [stream.add_step(batch_from_scene(scene, frames=[t])) for t in range(len(scene.frames))]
    return stream, out


@cache
def _rig_320(seed: int, n_steps: int, kind: str = "outward", path: str = "arc") -> MovingRig:
    opts = MotionOptions(kind=kind, path=path, seed=seed, n_steps=n_steps, width=320, height=240)  # type: ignore[arg-type]
    return make_moving_rig(opts)


def test_stream_outward_rig_reaches_the_batch_targets() -> None:
    """An outward rig of 4 cameras that never share a view at one instant, streamed one step at a
    time from priors 1.1 deg / 50 mm off (320x240, as the motion benchmark): after its steps the
    extrinsics meet the batch solve's targets, every camera ``ok`` and linked by overlap across
    time, the rig poses in the smoother never more than the window."""
    rig = _rig_320(seed=1, n_steps=18)
    opts = MotionStreamOptions(bootstrap_steps=6, window_steps=8)
    stream, out = _stream(rig, opts)
    assert [s.stats["phase"] for s in out[:6]] == ["waiting"] * 5 + ["bootstrap"]
    assert all(s.stats["phase"] == "stream" for s in out[6:])
    prior_err = _errors(rig, [rig.scene.priors[c] for c in rig.scene.camera_ids])  # type: ignore[index]
    assert np.allclose(prior_err[:, 0], 1.1) and np.allclose(prior_err[:, 1], 50.0)
    err = _errors(rig, out[-1].T_ref_cam)
    assert err[:, 0].mean() <= 0.1 and err[:, 1].mean() <= 3.0, err
    assert err[:, 0].max() <= 0.2 and err[:, 1].max() <= 6.0, err
    for cid in rig.scene.camera_ids[1:]:
        st = out[-1].camera_status[cid]
        assert st["status"] == "ok", st
        assert st["linked_by"] == "overlap"
    assert max(s.stats["variables"] for s in out) == opts.window_steps + 4
    # the rig path of the steps that left the window kept their last estimate
    res = stream.result()
    assert len(res.T_world_rig) == 18
    path_err = max(translation_error_mm(a, b) for a, b in zip(rig.T_world_rig, res.T_world_rig, strict=True))
    assert path_err < 30.0
    assert all(np.all(np.isfinite(C)) for C in res.cov)


def test_stream_holds_a_bounded_graph() -> None:
    """After the window fills, every step marginalises the oldest rig pose: the smoother holds
    the window's rig poses and the extrinsics, and a bounded number of factors, however many
    steps went by."""
    rig = _rig(seed=2, n_steps=16)
    opts = MotionStreamOptions(bootstrap_steps=3, window_steps=3)
    _, out = _stream(rig, opts)
    full = [s for s in out if s.step >= opts.window_steps]
    assert len(full) == 13
    variables = [s.stats["variables"] for s in full]
    assert variables == [opts.window_steps + 4] * len(full), variables
    factors = [s.stats["factors"] for s in full]
    # per step the factors of its views, one marginal per step that left and the priors: not a
    # growth with the steps
    assert max(factors[-5:]) <= 1.5 * max(factors[:5]), factors


def test_stream_still_rig_names_the_cameras_linked_only_by_motion() -> None:
    """A still mixed rig (two pairs that overlap within, never between): the pair with the
    reference is linked by overlap; the other two cameras only the rig's motion could link, and
    the status says so, with the motion that would."""
    rig = _rig(kind="mixed", path="still", seed=0, n_steps=6)
    _, out = _stream(rig, MotionStreamOptions(bootstrap_steps=3, window_steps=4))
    st = out[-1].camera_status
    assert st["c1"]["linked_by"] == "overlap" and st["c1"]["status"] in ("ok", "weak")
    for cid in ("c2", "c3"):
        assert st[cid]["status"] == "unconstrained", st[cid]
        assert st[cid]["linked_by"] == "motion only"
        assert "stood still" in st[cid]["reason"]
        assert "rotate it about its vertical axis by 90 deg" in st[cid]["advice"]


def test_cli_stream_of_a_moving_rig(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = _rig(n_steps=8)
    write_scene(rig.scene, tmp_path / "s")
    out = tmp_path / "calib.json"
    code = main(["calibrate", str(tmp_path / "s"), "--stream", "--prior", "scene", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert code == 0, capsys.readouterr().err
    assert doc["format"] == "gmac-calibration/1" and set(doc["cameras"]) == set(rig.scene.camera_ids)
    stats = doc["stats"]
    assert stats["batches"] == 8 and len(stats["batch_seconds"]) == 8 and len(stats["rig_path"]) == 8
    assert len(stats["unconstrained"]) == 8 and stats["unconstrained"][0] == ["c1", "c2", "c3"]
    assert stats["unconstrained"][-1] == []
    gt = rig.scene.ground_truth
    assert gt is not None
    for cid in rig.scene.camera_ids[1:]:
        T = np.array(doc["cameras"][cid]["T_ref_cam"])
        assert rotation_error_deg(gt[cid], T) < 0.4 and translation_error_mm(gt[cid], T) < 10.0
    assert main(["calibrate", str(tmp_path / "s"), "--stream", "--records", str(tmp_path / "r")]) == 2
    assert "--records: not for a moving rig" in capsys.readouterr().err


def test_stream_straight_line_names_the_unobserved_directions() -> None:
    """Straight-line motion through the stream: what the steps so far leave unobserved (each
    camera's translation and its rotation about the direction of travel) is named, with the
    motion that would observe it, and stays at the start; the extrinsics' weak priors do not
    count as data (they would make those directions look observed)."""
    rig = _rig(path="line", seed=0, n_steps=8)
    assert rig.scene.priors is not None
    _, out = _stream(rig, MotionStreamOptions(bootstrap_steps=4, window_steps=4))
    travel = rig.T_world_rig[-1][:3, 3] / np.linalg.norm(rig.T_world_rig[-1][:3, 3])
    assert out[-1].stats["phase"] == "stream"
    for n, cid in enumerate(rig.scene.camera_ids[1:], start=1):
        st = out[-1].camera_status[cid]
        assert st["status"] == "unconstrained", st
        kinds = [u["kind"] for u in st["unobserved"]]
        assert kinds.count("translation") == 3, st["unobserved"]
        rot = [np.asarray(u["axis"]) for u in st["unobserved"] if u["kind"] == "rotation"]
        assert len(rot) == 1 and abs(float(rot[0] @ travel)) > 0.98
        assert "translation only" in st["reason"] and "turn the rig" in st["advice"]
        assert translation_error_mm(rig.scene.priors[cid], out[-1].T_ref_cam[n]) < 5.0


def test_depth_agreement_counts_each_pair_as_alone_and_falls_off_a_moved_view() -> None:
    """The vectorized count of many view pairs (different targets, one without a source) equals
    each pair counted alone; at the truth the overlapping pairs agree on many points, and moving one
    view 10 cm along its axis takes them off (only its own pairs)."""
    from gmac_graph.measure.association import prepare
    from gmac_graph.measure.odometry import DepthAgreement
    from gmac_graph.solve.motion import view_batch

    rig = _rig()
    scene = rig.scene
    steps = [batch_from_scene(scene, frames=[t]) for t in range(3)]
    batch, views = view_batch(steps)
    opt = SolveOptions()
    measured = prepare(batch, opt.association, opt.noise, np.random.default_rng(0))
    gt = scene.ground_truth
    assert gt is not None
    W = [
        rig.T_world_rig[views.step(v)] @ gt[scene.camera_ids[views.cam(v)]]
        for v in range(len(batch.camera_ids))
    ]
    # same camera one step apart (overlapping), and a far pair
    pairs = [(views.view(0, c), views.view(1, c)) for c in range(views.n_cameras)]
    pairs += [(views.view(1, 0), views.view(0, 0)), (views.view(2, 1), views.view(0, 3))]
    alone = [int(DepthAgreement(batch, measured, [p]).counts(W, 0.03).sum()) for p in pairs]
    together = DepthAgreement(batch, measured, pairs).counts(W, 0.03)
    assert together.tolist() == alone
    assert min(alone[: views.n_cameras]) > 50, alone
    moved = list(W)
    v = views.view(1, 2)
    moved[v] = W[v].copy()
    moved[v][:3, 3] += 0.1 * W[v][:3, 2]
    after = DepthAgreement(batch, measured, pairs).counts(moved, 0.03)
    for k, p in enumerate(pairs):
        if v in p:
            assert after[k] < 0.2 * together[k], (p, after[k], together[k])
        else:
            assert after[k] == together[k], p


def test_feature_cache_detects_each_image_once_and_matches_as_without() -> None:
    from gmac_graph.measure.features import FeatureCache, match_keypoints

    scene = _rig().scene
    steps = [batch_from_scene(scene, frames=[t]) for t in range(3)]
    noise = SolveOptions().noise
    cache = FeatureCache()
    for t in (1, 2):
        pair = RigBatch(
            camera_ids=["a", "b"],
            K=[steps[t - 1].K[0], steps[t].K[0]],
            reference=0,
            depths=[steps[t - 1].depths[0], steps[t].depths[0]],
            images=[steps[t - 1].images[0], steps[t].images[0]],
            n_frames=1,
        )
        plain = match_keypoints(pair, 800, 12, noise, [(0, 1)])
        cached = match_keypoints(pair, 800, 12, noise, [(0, 1)], cache)
        assert plain.keys() == cached.keys() and (0, 1) in plain
        for k in plain:
            assert np.array_equal(plain[k].X_i, cached[k].X_i) and np.array_equal(
                plain[k].uv_j, cached[k].uv_j
            )
    # three captures, the middle one matched twice: detected once
    assert len(cache._seen) == 3
