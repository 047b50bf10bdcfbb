"""Prior providers: similarity alignment and metric scale, the scene prior's validation, the
features prior on synthetic rigs and the TUM segments, and batch priors in the stream engine."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest

from gmac_graph.alignment import align_poses, apply_similarity, umeyama
from gmac_graph.geometry import perturb, rotation_error_deg, so3_exp, translation_error_mm
from gmac_graph.io.scene import Scene, load_scene
from gmac_graph.options import NoiseOptions, SolveOptions
from gmac_graph.priors import PriorError, PriorEstimate, make_prior, to_metric
from gmac_graph.priors.align import metric_scale, rescale
from gmac_graph.priors.features import FeaturesPrior
from gmac_graph.priors.scene_prior import ScenePrior
from gmac_graph.rig import RigBatch, batch_from_scene
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig
from tests import data


@cache
def rig(kind: str = "inward", seed: int = 100) -> Scene:
    return make_rig(SyntheticOptions(kind=kind, seed=seed, n_frames=1))


def batch_of(scene: Scene) -> RigBatch:
    return batch_from_scene(scene, SolveOptions())


def gt_list(scene: Scene) -> list[np.ndarray]:
    assert scene.ground_truth is not None
    return [scene.ground_truth[c] for c in scene.camera_ids]


def worst(scene: Scene, T: list[np.ndarray], only: list[bool] | None = None) -> tuple[float, float]:
    gt = gt_list(scene)
    keep = [k for k in range(len(T)) if only is None or only[k]]
    return (
        max(rotation_error_deg(gt[k], T[k]) for k in keep),
        max(translation_error_mm(gt[k], T[k]) for k in keep),
    )


# ----- alignment ---------------------------------------------------------------------------------


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    R = so3_exp(np.array([0.3, -1.2, 0.5]))
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = umeyama(src, dst)
    assert s == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-12)
    # a mirrored target still gives a rotation (det +1), never a reflection
    _s, R_m, _t = umeyama(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(R_m) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="umeyama"):
        umeyama(src[:1], dst[:1])


@pytest.mark.parametrize("n", [2, 6])
def test_align_poses_maps_a_scaled_moved_rig_back(n):
    rng = np.random.default_rng(n)
    truth = [np.eye(4)] + [perturb(np.eye(4), 20.0, 0.8, rng) for _ in range(n - 1)]
    G = perturb(np.eye(4), 40.0, 2.0, rng)  # another frame and a 0.3 scale: a network's output
    other = [G @ T for T in rescale(truth, 0.3, 0)]
    s, S = align_poses(other, truth, with_scale=True)
    back = apply_similarity(s, S, other)
    for a, b in zip(truth, back, strict=True):
        assert rotation_error_deg(a, b) < 1e-6 and translation_error_mm(a, b) < 1e-6
    assert s == pytest.approx(1 / 0.3, rel=1e-9)


def test_metric_scale_finds_the_sensor_scale_and_to_metric_applies_it():
    scene = rig("bar")
    batch = batch_of(scene)
    shrunk = rescale(gt_list(scene), 0.4, batch.reference)
    scale, share = metric_scale(batch, shrunk, NoiseOptions())
    assert scale == pytest.approx(2.5, rel=0.03) and share > 0.5
    n = len(shrunk)
    est = PriorEstimate(T_ref_cam=shrunk, sigma_rot_deg=[1.0] * n, sigma_trans_m=[0.1] * n, metric=False)
    fixed = to_metric(est, batch)
    assert fixed.metric and fixed.stats["metric_scale"] == pytest.approx(scale)
    for T_gt, T in zip(gt_list(scene)[1:], fixed.T_ref_cam[1:], strict=True):
        # each camera within 3% of its distance to the reference
        assert translation_error_mm(T_gt, T) < 0.03 * 1000 * np.linalg.norm(T_gt[:3, 3])
    # metric estimates pass through untouched
    assert to_metric(fixed, batch) is fixed


def test_metric_scale_needs_two_cameras_with_depth():
    scene = rig("bar")
    batch = batch_of(scene)
    blind = dataclasses.replace(batch, depths=[batch.depths[0]] + [None] * (len(batch.depths) - 1))
    scale, share = metric_scale(blind, gt_list(scene), NoiseOptions())
    assert np.isnan(scale) and share == 0.0


# ----- the scene prior and the registry ----------------------------------------------------------


def test_scene_prior_validates_and_normalizes():
    scene = rig()
    batch = batch_of(scene)
    assert scene.priors is not None
    # priors expressed in another frame come back relative to the reference
    G = perturb(np.eye(4), 30.0, 1.0, np.random.default_rng(1))
    moved = {c: G @ T for c, T in scene.priors.items()}
    est = ScenePrior(moved).estimate(batch)
    for c, T in zip(scene.camera_ids, est.T_ref_cam, strict=True):
        assert translation_error_mm(scene.priors[c], T) < 1e-6
    assert est.metric and est.sigma_rot_deg[0] == 0.0 and est.sigma_rot_deg[1] == 5.0
    with pytest.raises(PriorError, match="priors: the scene has no 'priors'"):
        ScenePrior(None).estimate(batch)
    with pytest.raises(PriorError, match="unknown camera id"):
        ScenePrior({**scene.priors, "zz": np.eye(4)}).estimate(batch)
    with pytest.raises(PriorError, match="no prior for camera"):
        ScenePrior({c: T for c, T in scene.priors.items() if c != "c3"}).estimate(batch)
    with pytest.raises(Exception, match=r"priors\[c2\]"):
        ScenePrior({**scene.priors, "c2": np.eye(4) * 2}).estimate(batch)


def test_make_prior_names_what_is_wrong(tmp_path):
    with pytest.raises(PriorError, match="--prior: expected one of"):
        make_prior("colmap")
    with pytest.raises(PriorError, match="--backbone-checkpoint: required for --prior vggt"):
        make_prior("vggt")
    with pytest.raises(PriorError, match="--device"):
        make_prior("vggt", checkpoint=tmp_path / "x.pt", device="tpu")
    assert make_prior("features").name == "features"


# ----- the features prior ------------------------------------------------------------------------
# (its sources, verification and cycle check one by one: tests/test_priors_sources.py)

HARD = {
    # the rigs the old default could not place (issue 11), with the sensor artefacts
    "inward60": dict(kind="inward", spacing_deg=60.0, artefacts=("all",)),
    "outward100": dict(kind="outward", fov_deg=100.0, artefacts=("all",)),
}


@cache
def hard_rig(name: str, seed: int = 100) -> Scene:
    return make_rig(SyntheticOptions(seed=seed, n_frames=1, **HARD[name]))  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["inward", "bar", "outward", "inward60", "outward100"])
def test_features_prior_places_every_camera_of_a_synthetic_rig(kind):
    scene = hard_rig(kind) if kind in HARD else rig(kind)
    est = FeaturesPrior().estimate(batch_of(scene))
    assert est.stats["unplaced"] == [] and all(est.placed)
    rot, trans = worst(scene, est.T_ref_cam)
    # inside the refinement's basin (issue 11: 5 deg / 150 mm), with a margin
    assert rot < 3.0 and trans < 100.0, (rot, trans)
    assert est.metric and all(np.isfinite(est.sigma_trans_m))
    assert len(est.stats["edges"]) >= len(scene.cameras) - 1
    placed = est.stats["placed_by_source"]
    assert sum(placed.values()) == len(scene.cameras) - 1
    if kind == "inward60":
        # 60 deg apart: only the rectified floor sees through the perspective change
        assert placed["plane-sift"] >= 1 and placed["pnp"] + placed["plane-sift"] + placed["chain"] == 5


def test_features_prior_leaves_a_camera_without_data_unplaced_and_says_why():
    scene = rig("bar")
    batch = batch_of(scene)
    blind = dataclasses.replace(
        batch,
        depths=[*batch.depths[:-1], None],
        images=[*batch.images[:-1], None],
    )
    est = FeaturesPrior().estimate(blind)
    cid = scene.camera_ids[-1]
    assert est.stats["unplaced"] == [cid]
    assert est.stats["unplaced_reasons"] == {cid: "no depth and no image"}
    assert not est.placed[-1] and np.isinf(est.sigma_trans_m[-1])
    np.testing.assert_allclose(est.T_ref_cam[-1], np.eye(4))
    rot, trans = worst(scene, est.T_ref_cam, est.placed)
    assert rot < 1.0 and trans < 40.0


def test_features_prior_reports_a_camera_that_sees_another_scene_unplaced():
    """A camera whose frame comes from another rig overlaps nobody: no hypothesis verifies, so
    it is reported unplaced with the verification's reason instead of being put anywhere."""
    scene = rig("bar")
    other = hard_rig("outward100")
    batch = batch_of(scene)
    ob = batch_of(other)
    stray = dataclasses.replace(
        batch,
        K=[*batch.K[:-1], ob.K[2]],
        depths=[*batch.depths[:-1], ob.depths[2]],
        images=[*batch.images[:-1], ob.images[2]],
    )
    est = FeaturesPrior().estimate(stray)
    cid = scene.camera_ids[-1]
    assert est.stats["unplaced"] == [cid]
    assert est.stats["unplaced_reasons"][cid].startswith("no verified pair")
    assert all(est.placed[:-1])


@pytest.mark.parametrize("segment", ["seg_a", "seg_b", "seg_c"])
def test_features_prior_places_every_tum_camera(segment):
    """Weak texture (seg_b: plain cabinet faces on a white floor, 12 deg / 35 cm between views):
    the planes and the chains place what SIFT cannot."""
    path = data.require(f"{data.TUM}/{segment}")
    scene = load_scene(path)
    est = FeaturesPrior().estimate(batch_of(scene))
    assert est.stats["unplaced"] == []
    rot, trans = worst(scene, est.T_ref_cam)
    assert rot < 3.0 and trans < 100.0, (rot, trans)
    # every triangle of verified pairs closes after the cycle check
    assert est.stats["triangles"]["checked"] >= 1


# ----- batch priors in the stream engine ---------------------------------------------------------


def test_engine_aligns_a_non_metric_batch_prior_and_keeps_it_weak():
    from gmac_graph.rig import rig_batch
    from gmac_graph.solve.engine import Engine, EngineOptions

    scene = make_rig(SyntheticOptions(kind="bar", seed=3, n_frames=2))
    ids = scene.camera_ids
    K = [c.K for c in scene.cameras]
    assert scene.priors is not None
    eng = Engine(ids, K, 0, [scene.priors[c] for c in ids], EngineOptions())
    frames = [rig_batch(ids, K, 0, [f.depths[c] for c in ids]) for f in scene.frames]
    rec0 = eng.add_batch(frames[0])
    before = eng.estimate
    assert before is not None
    # a network-like prior: the truth in another frame, at a third of the scale
    G = perturb(np.eye(4), 25.0, 0.5, np.random.default_rng(2))
    net = [G @ T for T in rescale(gt_list(scene), 1 / 3, 0)]
    n = len(ids)
    prior = PriorEstimate(T_ref_cam=net, sigma_rot_deg=[1.0] * n, sigma_trans_m=[0.05] * n, metric=False)
    rec = eng.add_batch(frames[1], prior=prior)
    batch_priors = [p for p in rec.priors if p[0] == "prior"]
    assert len(batch_priors) == n - 1 and rec.stats["batch_prior"] == n - 1
    for _kind, c, _e, T, scale in batch_priors:
        # aligned onto the current estimate: within the estimate's error of the truth
        assert rotation_error_deg(scene.ground_truth[ids[c]], T) < 0.2
        assert translation_error_mm(scene.ground_truth[ids[c]], T) < 5.0
        assert scale == pytest.approx(np.sqrt(2.0))
    after = eng.estimate
    assert after is not None
    for a, b in zip(before.T_ref_cam, after.T_ref_cam, strict=True):
        assert translation_error_mm(a, b) < 5.0
    # and a record with batch priors replays to the same state
    again = Engine.replay(ids, K, 0, [scene.priors[c] for c in ids], [rec0, rec], EngineOptions())
    assert again.estimate is not None and again.estimate.version == 2
    for a, b in zip(after.T_ref_cam, again.estimate.T_ref_cam, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
