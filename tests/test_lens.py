"""Lens models, the pinhole view, depth registration, and the generator's real cameras (issue 20)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from gmac_graph.geometry import invert, rotation_error_deg, translation_error_mm
from gmac_graph.io.scene import SceneError, load_scene, write_scene
from gmac_graph.measure.lens import (
    DepthSensor,
    Lens,
    LensError,
    check_lens,
    distort,
    fold_radius,
    lens_from_json,
    make_view,
    pixel_rays,
    register_depth,
    resample_depth,
    undistort,
)
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene
from gmac_graph.rig import batch_from_scene
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

K640 = np.array([[320.0, 0.0, 319.5], [0.0, 320.0, 239.5], [0.0, 0.0, 1.0]])  # 90 deg across
LENS_90 = (-0.30, 0.12, 0.0006, -0.0004, -0.01)


def _radtan(rng: np.random.Generator, n: int) -> tuple[float, ...]:
    c = [rng.uniform(-0.3, -0.1), rng.uniform(0.02, 0.1), rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3)]
    if n >= 5:
        c.append(rng.uniform(-0.01, 0.01))
    if n >= 8:
        c += [rng.uniform(0.0, 0.1), rng.uniform(0.0, 0.02), rng.uniform(0.0, 0.005)]
    if n >= 12:
        c += list(rng.uniform(-1e-3, 1e-3, 4))
    return tuple(float(v) for v in c)


@pytest.mark.parametrize("n", [4, 5, 8, 12])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_radtan_matches_opencv_and_inverts(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    lens = Lens("radtan", _radtan(rng, n))
    xy = rng.uniform(-0.7, 0.7, (500, 2))
    P = np.concatenate([xy, np.ones((500, 1))], axis=1)
    uv_cv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K640, np.array(lens.coeffs))
    uv = distort(lens, xy) * 320.0 + [319.5, 239.5]
    np.testing.assert_allclose(uv, uv_cv[:, 0], atol=1e-9)
    np.testing.assert_allclose(undistort(lens, distort(lens, xy)), xy, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fisheye_matches_opencv_and_inverts(seed: int) -> None:
    rng = np.random.default_rng(seed)
    lens = Lens(
        "fisheye",
        tuple(float(v) for v in rng.uniform([-0.02, -0.005, 0.0, -1e-4], [0.03, 0.005, 1e-3, 1e-4])),
    )
    assert fold_radius(lens)[0] > 3.0  # monotonic out to 72 deg
    xy = rng.uniform(-2.0, 2.0, (500, 2))  # out to 70 deg off the axis
    P = np.concatenate([xy, np.ones((500, 1))], axis=1)[:, None, :]
    uv_cv, _ = cv2.fisheye.projectPoints(P, np.zeros(3), np.zeros(3), K640, np.array(lens.coeffs))
    np.testing.assert_allclose(distort(lens, xy) * 320.0 + [319.5, 239.5], uv_cv[:, 0], atol=1e-9)
    np.testing.assert_allclose(undistort(lens, distort(lens, xy)), xy, atol=1e-9)


@pytest.mark.parametrize("lens", [Lens("radtan", LENS_90), Lens("fisheye", (0.02, -0.006, 0.001, -0.0002))])
def test_pixel_rays_round_trip_over_the_whole_image(lens: Lens) -> None:
    rays = pixel_rays(lens, K640, 640, 480)
    ok = np.isfinite(rays[0])
    assert ok.mean() > 0.99
    xy = np.stack([rays[0][ok], rays[1][ok]], axis=1)
    uv = distort(lens, xy) * 320.0 + [319.5, 239.5]
    cols, rows = np.meshgrid(np.arange(640.0), np.arange(480.0))
    err = np.abs(uv - np.stack([cols[ok], rows[ok]], axis=1))
    assert float(err.max()) < 1e-6


def test_bad_coefficients_are_rejected_with_the_field() -> None:
    with pytest.raises(LensError, match=r"cameras\[2\].dist: expected finite"):
        lens_from_json([0.1, float("nan"), 0, 0, 0], None, "cameras[2]")
    with pytest.raises(LensError, match="dist_model"):
        lens_from_json([0.1, 0, 0, 0], "kb8", "cameras[0]")
    with pytest.raises(LensError, match="4 numbers"):
        lens_from_json([0.1, 0, 0, 0, 0], "fisheye", "cameras[0]")
    with pytest.raises(LensError, match="tilted"):
        lens_from_json([0.1] * 12 + [0.01, 0.0], "radtan", "cameras[0]")
    # k1 = -0.3 alone on a 90 deg lens turns back before the corner: two rays on one pixel
    with pytest.raises(LensError, match="not monotonic"):
        check_lens(Lens("radtan", (-0.3, 0.0, 0.0, 0.0, 0.0)), K640, 640, 480, "cameras[1]")
    check_lens(Lens("radtan", LENS_90), K640, 640, 480, "cameras[1]")  # k2 > 0 keeps it rising


def test_scene_with_a_folding_lens_names_the_camera(tmp_path) -> None:
    scene = make_rig(
        SyntheticOptions(kind="bar", n_cameras=2, n_frames=1, width=64, height=48, fx=40.0, seed=1)
    )
    write_scene(scene, tmp_path)
    doc = json.loads((tmp_path / "scene.json").read_text())
    doc["cameras"][1]["dist"] = [-0.6, 0.0, 0.0, 0.0, 0.0]
    (tmp_path / "scene.json").write_text(json.dumps(doc))
    with pytest.raises(SceneError, match=r"cameras\[1\]\.dist.*not monotonic.*camera c1"):
        load_scene(tmp_path)
    doc["cameras"][1]["dist"] = [0.0, 0.0, 0.0, 0.0]
    doc["cameras"][1]["dist_model"] = "fisheye"
    (tmp_path / "scene.json").write_text(json.dumps(doc))
    back = load_scene(tmp_path)
    assert back.cameras[1].dist_model == "fisheye" and back.cameras[0].dist is None


def test_depth_resampling_never_blends_across_an_edge() -> None:
    depth = np.full((40, 60), 2.0)
    depth[:, 30:] = 1.0  # a step of 1 m at column 30
    ys, xs = np.mgrid[0:40, 0:60].astype(np.float32)
    out = resample_depth(depth, xs + 0.37, ys + 0.61)  # shifted by a fraction of a pixel
    assert set(np.unique(out[:-1, :-1])) <= {1.0, 2.0}  # no value between the two sides
    plane = 1.5 + 0.01 * np.mgrid[0:40, 0:60][1]  # a slanted plane is read exactly (bilinear)
    out = resample_depth(plane, xs + 0.37, ys + 0.61)
    np.testing.assert_allclose(out[:-1, :-1], (plane + 0.0037)[:-1, :-1], atol=1e-12)


def test_register_depth_keeps_the_nearest_surface() -> None:
    K = np.array([[50.0, 0.0, 15.5], [0.0, 50.0, 11.5], [0.0, 0.0, 1.0]])
    depth = np.full((24, 32), 3.0)
    depth[8:16, 8:16] = 1.0  # a near square in front of a far wall
    T = np.eye(4)
    T[0, 3] = 0.05
    sensor = DepthSensor(width=32, height=24, K=K, lens=None, T_color_depth=T)
    out = register_depth(depth, sensor, K, 32, 24)
    # the near square moves 50 * 0.05 / 1.0 = 2.5 px, the wall 0.83 px: where both land, near wins
    assert np.isclose(out[12, 12], 1.0) and np.isclose(out[12, 17], 1.0)
    assert np.isclose(out[2, 2], 3.0)
    assert set(np.round(np.unique(out), 6)) <= {0.0, 1.0, 3.0}


@pytest.mark.parametrize("seed", [3, 4])
def test_generator_renders_through_the_lens(seed: int) -> None:
    """Each pixel's depth is the surface on that pixel's own ray: a point lifted through one
    camera's lens lands, through the other's, on depth that agrees with it (noise-free); the
    same check with the lens ignored does not."""
    opts = SyntheticOptions(
        kind="bar", n_cameras=2, n_frames=1, fov_deg=90.0, dist=LENS_90, depth_noise=False, seed=seed
    )
    scene = make_rig(opts)
    cam0, cam1 = scene.cameras
    lens = cam0.lens
    assert lens is not None
    T_1_0 = invert(scene.ground_truth["c1"]) @ scene.ground_truth["c0"]
    d0, d1 = scene.frames[0].depths["c0"], scene.frames[0].depths["c1"]

    def agreement(through_lens: bool) -> float:
        rays = pixel_rays(lens if through_lens else None, cam0.K, 640, 480)
        ok = d0 > 0
        X = rays[:, ok] * d0[ok]
        p = T_1_0[:3, :3] @ X + T_1_0[:3, 3:]
        xy = (p[:2] / p[2]).T
        xy_d = distort(lens, xy) if through_lens else xy
        uv = xy_d * [cam1.K[0, 0], cam1.K[1, 1]] + cam1.K[:2, 2]
        c, r = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        inside = (c >= 0) & (c < 640) & (r >= 0) & (r < 480) & (p[2] > 0)
        z = d1[r[inside], c[inside]]
        good = z > 0
        return float(np.median(np.abs(z[good] - p[2, inside][good])))

    assert agreement(True) < 0.004  # nearest-pixel lookup on slanted surfaces, nothing more
    assert agreement(False) > 3 * agreement(True)


@pytest.mark.parametrize("seed", [5, 6])
def test_unregistered_depth_is_registered_into_colour(seed: int) -> None:
    """A depth sensor 25 mm beside colour, registered at load, agrees with the depth the colour
    camera itself would have measured (the same rig and seed rendered registered)."""
    base = SyntheticOptions(kind="bar", n_cameras=2, n_frames=1, depth_noise=False, seed=seed)
    registered = make_rig(base)
    apart = make_rig(replace(base, depth_sensor_m=(0.025, 0.0, 0.0)))
    assert apart.cameras[0].depth is not None
    b_apart = batch_from_scene(apart)
    b_reg = batch_from_scene(registered)
    a, r = b_apart.depths[0].raw[0], b_reg.depths[0].raw[0]
    both = (a > 0) & (r > 0)
    assert both.mean() > 0.6
    assert float(np.median(np.abs(a[both] - r[both]))) < 0.002
    raw = apart.frames[0].depths["c0"]
    assert float(np.median(np.abs(raw[both] - r[both]))) > 0.002  # unregistered it would not agree


def test_lens_round_trips_through_scene_files(tmp_path) -> None:
    scene = make_rig(
        SyntheticOptions(
            kind="bar", n_cameras=2, n_frames=1, width=80, height=60, fov_deg=150.0, seed=2,
            dist=(0.02, -0.006, 0.001, -0.0002), dist_model="fisheye", depth_sensor_m=(0.02, 0.0, 0.0),
        )
    )  # fmt: skip
    write_scene(scene, tmp_path)
    back = load_scene(tmp_path)
    for a, b in zip(scene.cameras, back.cameras, strict=True):
        assert b.dist_model == "fisheye" and b.lens == a.lens
        assert b.depth is not None and a.depth is not None
        np.testing.assert_allclose(b.depth.T_color_depth, a.depth.T_color_depth)
        np.testing.assert_allclose(b.view.K, a.view.K)
    view = back.cameras[0].view
    assert view.width > 80 and view.height >= 60  # grown to hold the 150 deg field up to 65 deg


def test_view_keeps_the_focal_and_holds_the_image() -> None:
    view = make_view(K640, 640, 480, Lens("radtan", LENS_90))
    assert view.K[0, 0] == 320.0 and view.width > 640 and view.height > 480
    assert view.map_x is not None and view.map_y is not None
    inside = (view.map_x >= 0) & (view.map_x <= 639) & (view.map_y >= 0) & (view.map_y <= 479)
    assert inside.mean() > 0.6
    # the centre of the view is the centre of the image
    cx, cy = int(view.K[0, 2]), int(view.K[1, 2])
    assert math.isclose(float(view.map_x[cy, cx]), 319.5, abs_tol=1e-3)
    assert make_view(K640, 640, 480, None).map_x is None


@pytest.mark.parametrize("seed", [100, 101])
def test_solve_honours_the_lens(seed: int) -> None:
    """A forward rig with k1 = -0.3 calibrates within the issue's target once ``dist`` is read;
    the same images with the lens left out do not."""
    opts = SyntheticOptions(kind="bar", n_cameras=3, n_frames=1, fov_deg=90.0, dist=LENS_90, seed=seed)
    scene = make_rig(opts)
    calib = calibrate_scene(scene, SolveOptions(seed=seed), prior="scene")
    assert scene.ground_truth is not None
    errs = [
        (
            rotation_error_deg(scene.ground_truth[c], calib.poses()[c]),
            translation_error_mm(scene.ground_truth[c], calib.poses()[c]),
        )
        for c in scene.camera_ids[1:]
    ]
    assert max(e[0] for e in errs) < 0.1 and max(e[1] for e in errs) < 4.0, errs
    blind = replace(scene, cameras=[replace(c, dist=None) for c in scene.cameras])
    calib_b = calibrate_scene(blind, SolveOptions(seed=seed), prior="scene")
    worst_b = max(
        translation_error_mm(scene.ground_truth[c], calib_b.poses()[c]) for c in scene.camera_ids[1:]
    )
    assert worst_b > 2 * max(e[1] for e in errs)
