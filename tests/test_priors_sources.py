"""The features prior's parts one by one: plane hypotheses, rectified-plane features, FPFH's
RANSAC, the verification, the ambiguity rule, the cycle check, and ``gmac calibrate``'s exit 3
for a camera the prior cannot place."""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np

from gmac_graph.geometry import invert, perturb, rotation_error_deg, so3_exp, translation_error_mm
from gmac_graph.io.scene import Scene
from gmac_graph.priors.cycles import check_cycles, loop_error
from gmac_graph.priors.features import FeaturesPrior, PairOutcome
from gmac_graph.priors.fpfh import FpfhFeatures, fpfh_features, fpfh_hypotheses
from gmac_graph.priors.planes_reg import (
    Plane,
    extract_planes,
    plane_triplet_hypotheses,
    rectified_plane_hypotheses,
    rectify_plane,
)
from gmac_graph.priors.verify import Agreement, Verdict, VerifyOptions, verify_pair
from gmac_graph.priors.views import View, make_view
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig


@cache
def scene_of(kind: str, **kw: object) -> Scene:
    return make_rig(SyntheticOptions(kind=kind, seed=100, n_frames=1, **kw))  # type: ignore[arg-type]


def views_of(scene: Scene) -> list[View]:
    rng = np.random.default_rng(0)
    f = scene.frames[0]
    return [make_view(f.depths[c.id], f.images[c.id], c.K, 800, rng) for c in scene.cameras]


def gt_rel(scene: Scene, i: int, j: int) -> np.ndarray:
    """``T_j_i`` from the ground truth."""
    assert scene.ground_truth is not None
    ids = scene.camera_ids
    return invert(scene.ground_truth[ids[j]]) @ scene.ground_truth[ids[i]]


def _plane(n: np.ndarray, d: float) -> Plane:
    n = n / np.linalg.norm(n)
    return Plane(n=n, d=d, count=100, centroid=-d * n, inliers=np.zeros((0, 3)))


def _moved(p: Plane, T: np.ndarray) -> Plane:
    n = T[:3, :3] @ p.n
    return _plane(n, p.d - float(n @ T[:3, 3]))


def test_three_plane_pairs_fix_the_pose():
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.2, -0.5, 0.1]))
    T[:3, 3] = [0.4, -0.1, 0.3]
    pi = [
        _plane(np.array([0.0, -1.0, -0.3]), 1.2),  # a floor
        _plane(np.array([0.8, 0.1, -0.6]), 2.0),  # two walls
        _plane(np.array([-0.6, 0.1, -0.8]), 2.5),
    ]
    pj = [_moved(p, T) for p in reversed(pi)]  # j lists them in another order
    hyps = plane_triplet_hypotheses(pi, pj)
    errs = [(rotation_error_deg(T, H), translation_error_mm(T, H)) for H in hyps]
    assert min(e[0] + e[1] for e in errs) < 1e-6
    # two planes only: no triplet
    assert plane_triplet_hypotheses(pi[:2], pj[:2]) == []


def test_extract_planes_finds_the_floor_of_a_synthetic_room():
    scene = scene_of("inward", spacing_deg=60.0)
    v = views_of(scene)[0]
    planes = extract_planes(v, np.random.default_rng(0))
    assert planes, "no plane found"
    # the largest plane is the floor: its normal is the world's up in camera axes
    assert scene.ground_truth is not None
    floor = planes[0]
    # every floor point of the view lies on it: depth of the plane along the centre ray matches
    ray = np.linalg.inv(v.K) @ np.array([320.0, 400.0, 1.0])
    z_plane = -floor.d / float(floor.n @ ray)
    assert abs(z_plane - v.depth[400, 320]) < 0.02 + 0.01 * z_plane


def test_rectified_floor_matches_cameras_60_degrees_apart():
    """SIFT fails across 60 deg of perspective change; on the floor seen from above it does not."""
    scene = scene_of("inward", spacing_deg=60.0)
    vs = views_of(scene)
    rng = np.random.default_rng(0)
    sift = cv2.SIFT_create(nfeatures=1000, contrastThreshold=0.02)  # type: ignore[attr-defined]
    rect = []
    for v in vs[:2]:
        planes = extract_planes(v, rng)
        r = rectify_plane(v, planes[0], sift)
        assert r is not None and len(r.kp_ab) > 50
        rect.append([r])
    hyps = rectified_plane_hypotheses(rect[0], rect[1], rng)
    assert hyps
    T_gt = gt_rel(scene, 0, 1)
    T_best, _n = max(hyps, key=lambda h: h[1])
    assert rotation_error_deg(T_gt, T_best) < 3.0 and translation_error_mm(T_gt, T_best) < 100.0


def test_fpfh_ransac_recovers_a_rigid_motion_of_the_same_cloud():
    v = views_of(scene_of("bar"))[0]
    rng = np.random.default_rng(1)
    fi = fpfh_features(v, rng)
    assert len(fi.X) > 200 and fi.F.shape == (len(fi.X), 33)
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.1, 0.6, -0.2]))
    T[:3, 3] = [0.5, 0.0, -0.2]
    perm = rng.permutation(len(fi.X))
    # descriptors do not change under a rigid motion: the same ones, moved and shuffled
    fj = FpfhFeatures(
        X=(fi.X @ T[:3, :3].T + T[:3, 3])[perm], n=(fi.n @ T[:3, :3].T)[perm], F=fi.F[perm], voxel=fi.voxel
    )
    hyps = fpfh_hypotheses(fi, fj, rng)
    assert hyps
    assert rotation_error_deg(T, hyps[0]) < 0.01 and translation_error_mm(T, hyps[0]) < 1.0


def test_verification_accepts_the_right_pose_and_rejects_wrong_ones():
    scene = scene_of("bar")
    vs = views_of(scene)
    rng = np.random.default_rng(2)
    T_gt = gt_rel(scene, 1, 2)
    opt = VerifyOptions()
    right = verify_pair(vs[1], vs[2], perturb(T_gt, 2.0, 0.05, rng), opt)
    assert right.ok, right.reason
    assert rotation_error_deg(T_gt, right.T_j_i) < 0.5 and translation_error_mm(T_gt, right.T_j_i) < 15.0
    assert right.share > 0.7 and right.ncc > 0.5
    for rot, trans in ((25.0, 0.3), (0.0, 0.6), (90.0, 0.0)):
        wrong = verify_pair(vs[1], vs[2], perturb(T_gt, rot, trans, rng), opt)
        if wrong.ok:  # the refinement may pull a near miss back: then it must be right
            assert rotation_error_deg(T_gt, wrong.T_j_i) < 2.0
            assert translation_error_mm(T_gt, wrong.T_j_i) < 50.0
        else:
            assert wrong.reason != "verified"


def _verdict(T: np.ndarray, share: float, ncc: float) -> Verdict:
    a = Agreement(seen=500, agree=int(500 * share), violate=0, ncc=ncc)
    return Verdict(T_j_i=T, ij=a, ji=a, ok=True, reason="verified", H=np.eye(6) * 1e6)


def test_two_different_poses_that_both_fit_make_the_pair_ambiguous():
    prior = FeaturesPrior()
    T1 = np.eye(4)
    T2 = np.eye(4)
    T2[:3, :3] = so3_exp(np.array([0.0, np.pi, 0.0]))  # the symmetric twin, half a turn away
    out = PairOutcome()
    prior._decide(0, 1, [("planes", _verdict(T1, 0.9, 0.5)), ("planes", _verdict(T2, 0.9, 0.48))], out)
    assert out.edge is None and out.ambiguous and out.reason.startswith("ambiguous")
    # a clear winner is no ambiguity
    out = PairOutcome()
    prior._decide(0, 1, [("planes", _verdict(T1, 0.9, 0.7)), ("planes", _verdict(T2, 0.7, 0.2))], out)
    assert out.edge is not None and not out.ambiguous
    np.testing.assert_allclose(out.edge.T_j_i, T1)


def test_cycle_check_drops_the_pair_that_breaks_triangles():
    rng = np.random.default_rng(3)
    T_ref = [np.eye(4)] + [perturb(np.eye(4), 30.0, 1.0, rng) for _ in range(4)]
    rel = {(i, j): invert(T_ref[j]) @ T_ref[i] for i in range(5) for j in range(i + 1, 5)}
    assert loop_error(rel[(0, 1)], rel[(1, 2)], invert(rel[(0, 2)]))[0] < 1e-9
    rel[(1, 3)] = perturb(rel[(1, 3)], 20.0, 0.4, rng)  # a wrong pair that passed verification
    rep = check_cycles(rel)
    assert list(rep.dropped) == [(1, 3)] and "loop through" in rep.dropped[(1, 3)]
    assert len(rep.kept) == len(rel) - 1
    assert rep.triangles == 10 and rep.closed == 7  # (1, 3) is in three of the ten triangles
    # small errors close
    noisy = {e: perturb(T, 0.5, 0.01, rng) for e, T in rel.items() if e != (1, 3)}
    assert check_cycles(noisy).dropped == {}


def test_calibrate_exits_3_naming_the_camera_the_prior_cannot_place(tmp_path, capsys):
    from gmac_graph.cli import main
    from gmac_graph.io.scene import write_scene

    scene = make_rig(SyntheticOptions(kind="bar", n_cameras=3, seed=5, n_frames=1))
    last = scene.camera_ids[-1]
    f = scene.frames[0]
    f.depths[last] = np.zeros_like(f.depths[last])  # a camera whose sensor gave nothing
    f.images[last] = np.full_like(f.images[last], 128)
    folder = write_scene(scene, tmp_path / "scene")
    out = tmp_path / "calib.json"
    code = main(["calibrate", str(folder.parent if folder.is_file() else folder), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 3, err
    lines = [ln for ln in err.splitlines() if "not placed by the features prior" in ln]
    assert len(lines) == 1 and f"camera {last}:" in lines[0] and "no depth" in lines[0]
    assert out.is_file()
