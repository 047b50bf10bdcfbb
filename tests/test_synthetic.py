"""Tests of the synthetic RGB-D rig generator (gmac_graph.synthetic.generator)."""

from __future__ import annotations

import dataclasses
from functools import cache

import cv2
import numpy as np
import pytest

from gmac_graph.geometry import (
    backproject,
    check_pose_matrix,
    invert,
    project,
    rotation_error_deg,
    transform,
    translation_error_mm,
)
from gmac_graph.io.scene import Scene, load_scene, write_scene
from gmac_graph.synthetic.generator import SyntheticOptions, depth_noise_sigma, make_rig

SMALL = SyntheticOptions(width=320, height=240, fx=262.5)  # half resolution, same field of view


@cache
def rig(kind: str = "inward", seed: int = 0, noise: bool = False, **kw: object) -> Scene:
    """Generated scenes are cached: several tests read the same one (they must not modify it)."""
    opts = dataclasses.replace(SMALL, kind=kind, seed=seed, depth_noise=noise, **kw)  # type: ignore[arg-type]
    return make_rig(opts)


def bilinear(depth, u, v):
    """Bilinear depth at (u, v); valid where the 4 pixels are measured and span no depth edge."""
    H, W = depth.shape
    finite = np.isfinite(u) & np.isfinite(v)
    u = np.where(finite, u, -1.0)
    v = np.where(finite, v, -1.0)
    c0, r0 = np.floor(u), np.floor(v)
    inside = (c0 >= 0) & (c0 < W - 1) & (r0 >= 0) & (r0 < H - 1)
    c = np.where(inside, c0, 0).astype(np.int64)
    r = np.where(inside, r0, 0).astype(np.int64)
    a, b = u - c, v - r
    d00, d01, d10, d11 = depth[r, c], depth[r, c + 1], depth[r + 1, c], depth[r + 1, c + 1]
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    ok = inside & (lo > 0) & (hi - lo <= 0.01 + 0.02 * lo)
    value = (1 - a) * (1 - b) * d00 + a * (1 - b) * d01 + (1 - a) * b * d10 + a * b * d11
    return value, ok


def reproject(scene, poses, frame, i, j, step=2):
    """Camera i's valid depth pixels (every ``step``-th row and column) moved into camera j with
    ``poses``: (dz = sampled depth in j minus predicted z, predicted z, sample valid, number of
    i's valid pixels used, their (row, col))."""
    fr = scene.frames[frame]
    di, dj = fr.depths[i], fr.depths[j]
    grid = np.zeros(di.shape, dtype=bool)
    grid[::step, ::step] = True
    rows, cols = np.nonzero(grid & (di > 0))
    P = backproject(scene.camera(i).K, np.stack([cols, rows], axis=1).astype(np.float64), di[rows, cols])
    Q = transform(invert(poses[j]) @ poses[i], P)
    uv = project(scene.camera(j).K, Q)
    value, ok = bilinear(dj, uv[:, 0], uv[:, 1])
    ok &= Q[:, 2] > 0.05
    return value - Q[:, 2], Q[:, 2], ok, len(rows), (rows, cols, uv)


def overlap(scene, frame, i, j):
    """Share of i's valid pixels that land on valid, consistent depth in j (true poses)."""
    dz, z, ok, n, _ = reproject(scene, scene.ground_truth, frame, i, j)
    return float(np.count_nonzero(ok & (np.abs(dz) < 0.01 + 0.01 * z)) / max(n, 1))


def normal_scatter_min_eig(depth, K):
    """Smallest eigenvalue of the mean n n^T of the surface normals a depth map shows: near 0
    when every surface is parallel (a single plane), 1/3 at best."""
    H, W = depth.shape
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    P = backproject(K, np.stack([cols, rows], -1).astype(np.float64), depth)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    zc = depth[1:-1, 1:-1]
    ok = (depth[1:-1, 2:] > 0) & (depth[1:-1, :-2] > 0) & (depth[2:, 1:-1] > 0) & (depth[:-2, 1:-1] > 0)
    ok &= (zc > 0) & (np.abs(dx[..., 2]) < 0.05 * zc) & (np.abs(dy[..., 2]) < 0.05 * zc)
    n = np.cross(dx, dy)[ok]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return float(np.linalg.eigvalsh(n.T @ n / len(n))[0])


# --------------------------------------------------------------------------------------------


def test_depth_noise_sigma_formula():
    z = np.array([0.4, 1.0, 2.0, 2.4, 6.0])
    expected = 0.0012 + 0.0019 * (z - 0.4) ** 2
    np.testing.assert_allclose(depth_noise_sigma(z), expected, rtol=1e-12)
    assert depth_noise_sigma(np.array([0.4]))[0] == pytest.approx(0.0012)
    assert depth_noise_sigma(np.array([2.4]))[0] == pytest.approx(0.0088)


@pytest.mark.parametrize("kind", ["inward", "bar", "outward"])
def test_shapes_dtypes_ids(kind):
    opts = dataclasses.replace(SMALL, kind=kind, n_cameras=4, n_frames=3, seed=3)
    s = make_rig(opts)
    ids = ["c0", "c1", "c2", "c3"]
    assert s.camera_ids == ids and s.reference == "c0"
    assert s.depth_scale == 1000.0
    assert isinstance(s.extra["description"], str) and kind in s.extra["description"]
    K = np.array([[262.5, 0.0, 159.5], [0.0, 262.5, 119.5], [0.0, 0.0, 1.0]])
    for cam in s.cameras:
        assert (cam.width, cam.height) == (320, 240)
        np.testing.assert_array_equal(cam.K, K)
    assert [f.t for f in s.frames] == [0.0, 1.0, 2.0]
    for fr in s.frames:
        assert sorted(fr.images) == ids and sorted(fr.depths) == ids
        for cid in ids:
            img, d = fr.images[cid], fr.depths[cid]
            assert img.dtype == np.uint8 and img.shape == (240, 320, 3)
            assert d.dtype == np.float64 and d.shape == (240, 320)
            assert np.all(np.isfinite(d)) and d.min() >= 0.0 and d.max() <= opts.max_range_m
            assert (d > 0).mean() > 0.6  # mostly measured
            assert img.std() > 20  # textured, not blank
    assert s.ground_truth is not None and s.priors is not None
    assert sorted(s.ground_truth) == ids and sorted(s.priors) == ids
    np.testing.assert_array_equal(s.ground_truth["c0"], np.eye(4))
    np.testing.assert_array_equal(s.priors["c0"], np.eye(4))
    for cid in ids:
        check_pose_matrix(s.ground_truth[cid], cid, tol=1e-9)
        check_pose_matrix(s.priors[cid], cid, tol=1e-9)
    # distinct camera poses
    centres = np.array([s.ground_truth[c][:3, 3] for c in ids])
    assert min(np.linalg.norm(centres[a] - centres[b]) for a in range(4) for b in range(a)) > 0.05


def test_deterministic_per_seed():
    opts = dataclasses.replace(SMALL, n_cameras=3, n_frames=2, seed=11)
    a, b = make_rig(opts), make_rig(opts)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        for cid in a.camera_ids:
            np.testing.assert_array_equal(fa.images[cid], fb.images[cid])
            np.testing.assert_array_equal(fa.depths[cid], fb.depths[cid])
    for cid in a.camera_ids:
        np.testing.assert_array_equal(a.ground_truth[cid], b.ground_truth[cid])
        np.testing.assert_array_equal(a.priors[cid], b.priors[cid])
    assert a.extra == b.extra
    c = make_rig(dataclasses.replace(opts, seed=12))
    assert not np.allclose(a.ground_truth["c1"], c.ground_truth["c1"])
    assert not np.array_equal(a.frames[0].depths["c0"], c.frames[0].depths["c0"])
    assert not np.array_equal(a.frames[0].images["c0"], c.frames[0].images["c0"])


def test_global_numpy_rng_untouched():
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    make_rig(dataclasses.replace(SMALL, n_cameras=2, n_frames=1, width=64, height=48, fx=52.5))
    np.testing.assert_array_equal(np.random.get_state()[1], before)


@pytest.mark.parametrize(("rot_deg", "trans_m"), [(1.1, 0.05), (3.0, 0.12), (0.0, 0.0)])
def test_priors_are_exact_perturbations(rot_deg, trans_m):
    opts = dataclasses.replace(
        SMALL,
        n_cameras=5,
        n_frames=1,
        width=64,
        height=48,
        fx=52.5,
        prior_rot_deg=rot_deg,
        prior_trans_m=trans_m,
    )
    s = make_rig(opts)
    np.testing.assert_array_equal(s.priors["c0"], np.eye(4))
    np.testing.assert_array_equal(s.ground_truth["c0"], np.eye(4))
    axes = []
    for cid in s.camera_ids[1:]:
        gt, prior = s.ground_truth[cid], s.priors[cid]
        assert rotation_error_deg(gt, prior) == pytest.approx(rot_deg, abs=1e-7)
        assert translation_error_mm(gt, prior) == pytest.approx(trans_m * 1000.0, abs=1e-6)
        axes.append(prior[:3, 3] - gt[:3, 3])
    if trans_m > 0:  # random directions, not one shared offset
        assert np.linalg.norm(axes[0] - axes[1]) > 1e-3


def test_priors_and_images_do_not_depend_on_noise_switch():
    clean, noisy = rig("bar", 4, noise=False), rig("bar", 4, noise=True)
    for cid in clean.camera_ids:
        np.testing.assert_array_equal(clean.priors[cid], noisy.priors[cid])
        np.testing.assert_array_equal(clean.frames[0].images[cid], noisy.frames[0].images[cid])


@pytest.mark.parametrize("kind", ["inward", "bar", "outward"])
def test_ground_truth_depth_and_intrinsics_are_consistent(kind):
    """Back-project camera i's noise-free depth, move it with the true relative pose, project it
    into camera j: it must land on j's depth (bilinear, away from edges) to well under 1 mm."""
    s = rig(kind, 1)
    ids = s.camera_ids
    checked = 0
    for f in range(len(s.frames)):
        for i in ids:
            for j in ids:
                if i == j:
                    continue
                dz, _, ok, _, _ = reproject(s, s.ground_truth, f, i, j)
                near = ok & (np.abs(dz) < 0.05)  # occluded points are not the same surface
                if np.count_nonzero(near) < 300:
                    continue  # cameras that do not overlap
                checked += 1
                assert np.median(np.abs(dz[near])) < 1e-3, (kind, f, i, j)
                assert np.percentile(np.abs(dz[near]), 90) < 5e-3, (kind, f, i, j)
    n = len(ids)
    pairs = n * (n - 1)
    expected = {"inward": pairs, "bar": pairs, "outward": 2 * (n - 1)}[kind]
    assert checked >= expected * len(s.frames)


def test_consistency_check_detects_wrong_poses():
    """The same check with the perturbed priors instead of the truth fails: it has teeth."""
    s = rig("inward", 1)
    for j in s.camera_ids[1:]:
        dz, _, ok, _, _ = reproject(s, s.priors, 0, "c0", j)
        near = ok & (np.abs(dz) < 0.05)
        assert np.count_nonzero(near) > 0
        assert np.median(np.abs(dz[near])) > 3e-3


def test_depth_noise_matches_sigma():
    clean, noisy = rig("bar", 4, noise=False), rig("bar", 4, noise=True)
    diffs, sigmas = {1.2: [], 2.0: [], 3.0: []}, {1.2: [], 2.0: [], 3.0: []}
    dropped = []
    for fc, fn in zip(clean.frames, noisy.frames, strict=True):
        for cid in clean.camera_ids:
            zc, zn = fc.depths[cid], fn.depths[cid]
            both = (zc > 0) & (zn > 0)
            dropped.append(np.count_nonzero((zc > 0) & (zn == 0)) / max(np.count_nonzero(zc > 0), 1))
            assert np.count_nonzero((zc == 0) & (zn > 0)) == 0  # noise never invents measurements
            for z0 in diffs:
                band = both & (np.abs(zc - z0) < 0.1)
                diffs[z0].append((zn - zc)[band])
                sigmas[z0].append(depth_noise_sigma(zc[band]))
    for z0 in diffs:
        d, sig = np.concatenate(diffs[z0]), np.concatenate(sigmas[z0])
        assert d.size > 2000, z0
        ratio = d.std() / np.sqrt(np.mean(sig**2))
        assert 0.8 < ratio < 1.2, (z0, ratio)
        assert abs(d.mean()) < 0.1 * sig.mean()
    # grazing-incidence dropout is a small share of the pixels
    assert max(dropped) < 0.05
    # noise is per pixel: neighbouring differences are uncorrelated
    d = noisy.frames[0].depths["c0"] - clean.frames[0].depths["c0"]
    ok = (noisy.frames[0].depths["c0"] > 0) & (clean.frames[0].depths["c0"] > 0)
    pair = ok[:, 1:] & ok[:, :-1]
    corr = np.corrcoef(d[:, 1:][pair], d[:, :-1][pair])[0, 1]
    assert abs(corr) < 0.05


def test_max_range_clips_depth():
    far = rig("inward", 2)
    near = rig("inward", 2, max_range_m=3.0)
    d_far, d_near = far.frames[0].depths["c0"], near.frames[0].depths["c0"]
    assert d_near.max() <= 3.0
    assert np.count_nonzero(d_near) < np.count_nonzero(d_far)
    keep = d_far <= 3.0
    np.testing.assert_array_equal(d_near[keep], d_far[keep])


def test_inward_every_pair_overlaps():
    for seed in (0, 1):
        s = rig("inward", seed)
        ids = s.camera_ids
        for f in range(len(s.frames)):
            for i in ids:
                for j in ids:
                    if i != j:
                        assert overlap(s, f, i, j) > 0.3, (seed, f, i, j)


def test_outward_overlap_adjacent_partial_opposite_none():
    s = rig("outward", 0)
    ids = s.camera_ids
    n = len(ids)
    for f in range(len(s.frames)):
        for k in range(n - 1):
            for a, b in ((ids[k], ids[k + 1]), (ids[k + 1], ids[k])):
                assert 0.1 < overlap(s, f, a, b) < 0.5, (f, a, b)
        for k in range(n - n // 2):
            assert overlap(s, f, ids[k], ids[k + n // 2]) < 0.02
            assert overlap(s, f, ids[k + n // 2], ids[k]) < 0.02


def test_bar_neighbours_overlap_strongly():
    s = rig("bar", 0)
    ids = s.camera_ids
    for f in range(len(s.frames)):
        for k in range(len(ids) - 1):
            assert overlap(s, f, ids[k], ids[k + 1]) > 0.5
    # a straight bar: the camera centres lie on a line, 0.2-0.3 m apart
    centres = np.array([s.ground_truth[c][:3, 3] for c in ids])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert np.all((steps > 0.19) & (steps < 0.31))
    direction = (centres[-1] - centres[0]) / np.linalg.norm(centres[-1] - centres[0])
    off_line = centres - centres[0] - np.outer((centres - centres[0]) @ direction, direction)
    assert np.abs(off_line).max() < 1e-9
    # facing roughly the same way as c0 (+-5 deg of yaw and pitch jitter each)
    for c in ids[1:]:
        z_axis = s.ground_truth[c][:3, 2]
        assert np.degrees(np.arccos(np.clip(z_axis[2], -1, 1))) < 15.0


def test_frames_change_the_scene_not_the_rig():
    s = rig("outward", 3)
    for cid in s.camera_ids:
        d0, d1 = s.frames[0].depths[cid], s.frames[1].depths[cid]
        both = (d0 > 0) & (d1 > 0)
        changed = np.count_nonzero(both & (np.abs(d0 - d1) > 0.01)) / np.count_nonzero(both)
        assert changed > 0.03, cid  # the objects moved
        assert np.median(np.abs(d0 - d1)[both]) < 1e-9  # the room (most pixels) did not


@pytest.mark.parametrize("kind", ["inward", "bar", "outward"])
def test_every_camera_sees_non_parallel_surfaces(kind):
    s = rig(kind, 2)
    for fr in s.frames:
        for cam in s.cameras:
            assert normal_scatter_min_eig(fr.depths[cam.id], cam.K) > 0.005, (kind, cam.id)


@pytest.mark.parametrize("kind", ["inward", "bar", "outward"])
def test_texture_has_many_orb_keypoints(kind):
    s = rig(kind, 0)
    orb = cv2.ORB_create(2000)
    for fr in s.frames:
        for cid, img in fr.images.items():
            assert len(orb.detect(img, None)) > 300, (kind, cid)


@pytest.mark.parametrize("kind", ["inward", "bar", "outward"])
def test_texture_is_a_property_of_the_surface(kind):
    """A surface point has the same colour in every camera that sees it (the texture and the
    Lambertian shading depend on the point, not on the camera)."""
    s = rig(kind, 1)
    fr = s.frames[0]
    for i, j in (("c0", "c1"), ("c2", "c3")):
        dz, z, ok, _, (rows, cols, uv) = reproject(s, s.ground_truth, 0, i, j)
        same = ok & (np.abs(dz) < 0.005 + 0.005 * z)
        assert np.count_nonzero(same) > 1000
        ci = fr.images[i][rows[same], cols[same]].astype(np.float64)
        rj, cj_ = np.rint(uv[same, 1]).astype(int), np.rint(uv[same, 0]).astype(int)
        cj = fr.images[j][rj, cj_].astype(np.float64)
        diff = np.abs(ci - cj).max(axis=1)
        assert np.median(diff) < 10, (kind, i, j)
        # ... while unrelated pixels differ a lot: the comparison can fail
        shuffled = np.abs(ci - np.roll(cj, 997, axis=0)).max(axis=1)
        assert np.median(shuffled) > 20


@pytest.mark.parametrize(("kind", "least"), [("bar", 100), ("outward", 20)])
def test_orb_matches_agree_with_ground_truth(kind, least):
    """ORB matches (ratio test) between neighbouring cameras land where the true poses and
    depth say they should."""
    s = rig(kind, 0)
    fr = s.frames[0]
    orb = cv2.ORB_create(2000)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    for i, j in (("c0", "c1"), ("c3", "c4")):
        ki, di = orb.detectAndCompute(fr.images[i], None)
        kj, dj = orb.detectAndCompute(fr.images[j], None)
        matches = [m for m, n in matcher.knnMatch(di, dj, k=2) if m.distance < 0.8 * n.distance]
        pi = np.array([ki[m.queryIdx].pt for m in matches])
        pj = np.array([kj[m.trainIdx].pt for m in matches])
        z, ok = bilinear(fr.depths[i], pi[:, 0], pi[:, 1])
        P = backproject(s.camera(i).K, pi[ok], z[ok])
        uv = project(s.camera(j).K, transform(invert(s.ground_truth[j]) @ s.ground_truth[i], P))
        err = np.linalg.norm(uv - pj[ok], axis=1)
        assert np.count_nonzero(err < 3.0) > least, (kind, i, j)


def test_write_load_round_trip(tmp_path):
    s = make_rig(dataclasses.replace(SMALL, kind="bar", n_cameras=3, n_frames=2, seed=5, depth_noise=True))
    write_scene(s, tmp_path)
    back = load_scene(tmp_path)
    assert back.camera_ids == s.camera_ids and back.reference == s.reference
    assert back.depth_scale == s.depth_scale
    for a, b in zip(s.cameras, back.cameras, strict=True):
        np.testing.assert_array_equal(a.K, b.K)
        assert (a.width, a.height) == (b.width, b.height)
    for cid in s.camera_ids:
        np.testing.assert_array_equal(back.ground_truth[cid], s.ground_truth[cid])
        np.testing.assert_array_equal(back.priors[cid], s.priors[cid])
    assert len(back.frames) == 2
    for fa, fb in zip(s.frames, back.frames, strict=True):
        assert fa.t == fb.t
        for cid in s.camera_ids:
            np.testing.assert_array_equal(fa.images[cid], fb.images[cid])
            np.testing.assert_array_equal(fa.depths[cid] > 0, fb.depths[cid] > 0)
            assert np.abs(fa.depths[cid] - fb.depths[cid]).max() <= 0.5 / s.depth_scale + 1e-12
    assert "description" in (tmp_path / "scene.json").read_text()


@pytest.mark.parametrize(
    "change",
    [
        {"kind": "sideways"},
        {"n_cameras": 1},
        {"n_frames": 0},
        {"width": 8},
        {"fx": 0.0},
        {"max_range_m": -1.0},
        {"prior_rot_deg": -1.0},
    ],
)
def test_bad_options_raise(change):
    with pytest.raises(ValueError):
        make_rig(dataclasses.replace(SMALL, **change))


def test_more_frames_extend_the_same_sequence():
    """Asking for more frames appends to the sequence: the first frames, the rig and the priors
    stay the same."""
    opts = dataclasses.replace(SMALL, kind="bar", n_cameras=3, seed=8, depth_noise=True)
    one = make_rig(dataclasses.replace(opts, n_frames=1))
    three = make_rig(dataclasses.replace(opts, n_frames=3))
    for cid in one.camera_ids:
        np.testing.assert_array_equal(one.ground_truth[cid], three.ground_truth[cid])
        np.testing.assert_array_equal(one.priors[cid], three.priors[cid])
        np.testing.assert_array_equal(one.frames[0].images[cid], three.frames[0].images[cid])
        np.testing.assert_array_equal(one.frames[0].depths[cid], three.frames[0].depths[cid])
