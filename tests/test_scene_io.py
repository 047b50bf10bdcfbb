"""Tests of scene and calibration I/O (gmac_graph.io.scene): the ``gmac-scene/1`` and
``gmac-calibration/1`` contracts of docs/formats.md."""

from __future__ import annotations

import dataclasses
import json
import math
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest

from gmac_graph.io.scene import (
    CALIBRATION_FORMAT,
    SCENE_FORMAT,
    Calibration,
    CameraEstimate,
    Scene,
    SceneError,
    calibration_from_json,
    load_scene,
    read_calibration,
    write_scene,
)
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig
from tests import data

SEG_A_NAME = "tum_fr3_cabinet/seg_a"
SEG_A = data.scene_dir(SEG_A_NAME) or data.SHIPPED[SEG_A_NAME]  # real data: tests/data.py

needs_seg_a = data.needs(SEG_A_NAME)


@cache
def small_rig(n_frames: int = 2) -> Scene:
    """A small synthetic rig (shared by tests, which must not modify it)."""
    return make_rig(SyntheticOptions(width=160, height=120, fx=130.0, n_cameras=3, n_frames=n_frames, seed=3))


def rotation(axis: list[float], deg: float) -> np.ndarray:
    rvec = np.asarray(axis, dtype=np.float64)
    rvec = rvec / np.linalg.norm(rvec) * math.radians(deg)
    R, _ = cv2.Rodrigues(rvec)
    return R


def rigid(axis: list[float], deg: float, t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation(axis, deg)
    T[:3, 3] = t
    return T


# --------------------------------------------------------------------------------------------
# write_scene + load_scene


def test_round_trip_synthetic(tmp_path: Path) -> None:
    scene = small_rig()
    path = write_scene(scene, tmp_path / "rig")
    assert path == tmp_path / "rig" / "scene.json"
    doc = json.loads(path.read_text())
    assert doc["format"] == SCENE_FORMAT
    # the written paths are relative to the scene folder
    for fr in doc["frames"]:
        for rel in [*fr["images"].values(), *fr["depths"].values()]:
            assert not Path(rel).is_absolute()
            assert (tmp_path / "rig" / rel).is_file()

    back = load_scene(tmp_path / "rig")
    assert back.camera_ids == ["c0", "c1", "c2"]
    assert back.reference == "c0"
    assert back.depth_scale == scene.depth_scale == 1000.0
    assert back.root == tmp_path / "rig"
    for a, b in zip(scene.cameras, back.cameras, strict=True):
        assert (b.id, b.width, b.height) == (a.id, 160, 120)
        np.testing.assert_allclose(b.K, a.K, rtol=0, atol=1e-12)
        assert b.K[0, 0] == 130.0 and b.K[0, 2] == pytest.approx(79.5)
        assert b.dist is None
    assert scene.ground_truth is not None and back.ground_truth is not None
    assert scene.priors is not None and back.priors is not None
    assert set(back.ground_truth) == set(back.priors) == {"c0", "c1", "c2"}
    for cid in back.camera_ids:
        np.testing.assert_allclose(back.ground_truth[cid], scene.ground_truth[cid], rtol=0, atol=1e-12)
        np.testing.assert_allclose(back.priors[cid], scene.priors[cid], rtol=0, atol=1e-12)
    # the priors are not the ground truth (otherwise the comparison above proves little)
    assert np.abs(back.priors["c1"] - back.ground_truth["c1"]).max() > 1e-3

    assert len(back.frames) == len(scene.frames) == 2
    half_unit = 0.5 / scene.depth_scale
    for fa, fb in zip(scene.frames, back.frames, strict=True):
        assert fb.t == fa.t
        assert set(fb.images) == set(fb.depths) == {"c0", "c1", "c2"}
        for cid in fa.images:
            assert fb.images[cid].dtype == np.uint8 and fb.images[cid].shape == (120, 160, 3)
            assert np.array_equal(fb.images[cid], fa.images[cid])  # PNG is lossless
            d_in, d_out = fa.depths[cid], fb.depths[cid]
            assert d_out.shape == (120, 160)
            assert np.array_equal(d_out == 0, d_in == 0)
            assert (d_in > 0).mean() > 0.5  # the synthetic room is mostly measured
            assert np.abs(d_out - d_in).max() <= half_unit + 1e-12  # quantized to 1/depth_scale
    # frames differ (objects are re-placed): a loader that repeated frame 0 would fail above
    assert not np.array_equal(back.frames[0].images["c1"], back.frames[1].images["c1"])


def test_round_trip_keeps_dist_and_depth_scale(tmp_path: Path) -> None:
    scene = small_rig(1)
    dist = np.array([0.1, -0.05, 0.001, -0.002, 0.01])
    cams = list(scene.cameras)
    cams[1] = dataclasses.replace(cams[1], dist=dist)
    edited = Scene(
        reference="c1",
        depth_scale=5000.0,
        cameras=cams,
        frames=scene.frames,
        priors=None,
        ground_truth=None,
    )
    write_scene(edited, tmp_path)
    back = load_scene(tmp_path / "scene.json")  # the file itself is accepted as well as its folder
    assert back.reference == "c1"
    assert back.depth_scale == 5000.0
    assert back.priors is None and back.ground_truth is None
    assert back.cameras[0].dist is None
    np.testing.assert_allclose(back.cameras[1].dist, dist)
    d_in, d_out = scene.frames[0].depths["c2"], back.frames[0].depths["c2"]
    assert np.abs(d_out - d_in).max() <= 0.5 / 5000.0 + 1e-12
    # finer units than millimetres: the quantization is really at 1/5000 m, not 1/1000 m
    assert np.abs(d_out - d_in).max() < 0.5 / 1000.0 - 1e-6


def test_unknown_extra_keys_are_ignored(tmp_path: Path) -> None:
    scene = small_rig(1)
    path = write_scene(scene, tmp_path)
    doc = json.loads(path.read_text())
    assert "description" in doc  # Scene.extra is written out
    doc["vendor_blob"] = {"nested": [1, 2, 3]}
    doc["priors_note"] = "hand-made"
    doc["cameras"][1]["serial"] = "XYZ-123"
    doc["cameras"][1]["model"] = {"name": "kinect"}
    doc["frames"][0]["exposure_us"] = 8000
    doc["frames"][0]["imu"] = [0.0, 9.81, 0.0]
    path.write_text(json.dumps(doc))
    back = load_scene(tmp_path)
    assert back.camera_ids == ["c0", "c1", "c2"]
    np.testing.assert_allclose(back.cameras[1].K, scene.cameras[1].K)
    assert np.array_equal(back.frames[0].images["c1"], scene.frames[0].images["c1"])


def test_load_images_false_skips_images_but_keeps_depth(tmp_path: Path) -> None:
    write_scene(small_rig(1), tmp_path)
    back = load_scene(tmp_path, load_images=False)
    assert back.frames[0].images == {}
    assert set(back.frames[0].depths) == {"c0", "c1", "c2"}


def test_missing_frame_t_defaults_to_index(tmp_path: Path) -> None:
    path = write_scene(small_rig(), tmp_path)
    doc = json.loads(path.read_text())
    for fr in doc["frames"]:
        del fr["t"]
    path.write_text(json.dumps(doc))
    assert [f.t for f in load_scene(tmp_path).frames] == [0.0, 1.0]


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda d: d.update(format="gmac-scene/2"), "format"),
        (lambda d: d.update(reference="nope"), "reference"),
        (lambda d: d.update(depth_scale=-5), "depth_scale"),
        (lambda d: d.update(frames=[]), "frames"),
        (lambda d: d["cameras"][2].update(width=0), "cameras[2].width"),
        (lambda d: d["cameras"][1].update(id="c0"), "cameras[1].id"),
        (lambda d: d["cameras"][0].update(dist=[0.1, 0.2]), "cameras[0].dist"),
        (lambda d: d["cameras"][0].update(dist="barrel"), "cameras[0].dist"),
        (lambda d: d["ground_truth"].update(c1=np.eye(3).tolist()), "ground_truth.c1"),
        (lambda d: d["priors"].update(c2=(2 * np.eye(4)).tolist()), "priors.c2"),
        (lambda d: d["frames"][0]["depths"].update(c7="depth/000_c0.png"), "frames[0].depths.c7"),
    ],
)
def test_load_scene_errors_name_the_field(tmp_path: Path, edit, expected: str) -> None:
    path = write_scene(small_rig(1), tmp_path)
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(SceneError) as info:
        load_scene(tmp_path)
    assert expected in str(info.value)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------------------------
# the real TUM scene


@needs_seg_a
def test_load_tum_seg_a() -> None:
    scene = load_scene(SEG_A)
    assert len(scene.cameras) == 6
    assert scene.camera_ids == [f"f000{k}" for k in range(1, 7)]
    assert scene.reference == "f0001"
    assert scene.depth_scale == 5000.0
    for cam in scene.cameras:
        assert (cam.width, cam.height) == (640, 480)
        np.testing.assert_allclose(cam.K, [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])
    assert len(scene.frames) == 1
    frame = scene.frames[0]
    assert set(frame.images) == set(frame.depths) == set(scene.camera_ids)
    for cid in scene.camera_ids:
        img, d = frame.images[cid], frame.depths[cid]
        assert img.shape == (480, 640, 3) and img.dtype == np.uint8
        assert img.std() > 10  # a real picture, not a blank
        assert d.shape == (480, 640)
        valid = d[d > 0]
        assert valid.size > 0.5 * d.size
        # metres, not PNG units (5000 per metre) nor millimetres
        assert 0.3 < float(np.median(valid)) < 5.0
        assert float(valid.max()) < 10.0
        assert float(valid.min()) > 0.1
    # exactly value / 5000 of the stored PNG
    raw = cv2.imread(str(SEG_A / "depth" / "0003_depth_raw.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(frame.depths["f0003"], raw.astype(np.float64) / 5000.0)

    assert scene.ground_truth is not None and scene.priors is not None
    assert set(scene.ground_truth) == set(scene.camera_ids)
    np.testing.assert_allclose(scene.ground_truth["f0001"], np.eye(4), atol=1e-9)
    # the other cameras are really moved (up to ~0.9 m along the trajectory)
    baselines = [np.linalg.norm(scene.ground_truth[c][:3, 3]) for c in scene.camera_ids[1:]]
    assert all(0.05 < b < 2.0 for b in baselines)
    assert baselines == sorted(baselines)


# --------------------------------------------------------------------------------------------
# gmac-calibration/1


def make_calibration() -> Calibration:
    rng = np.random.default_rng(7)
    cams = {}
    for n, cid in enumerate(["a", "b", "c"]):
        T = np.eye(4) if n == 0 else rigid([1.0, n, -0.5], 10.0 * n, [0.2 * n, -0.1, 0.05 * n])
        A = rng.standard_normal((6, 6)) * 1e-3
        cov = A @ A.T
        cams[cid] = CameraEstimate(
            T_ref_cam=T, sigma_rot_deg=0.01 * (n + 1), sigma_trans_m=0.002 * n, cov=cov
        )
    stats = {
        "batches": 1,
        "factors": {"depth": 3, "cycle": 1},
        "iterations": 12,
        "final_error": 3.25,
        "seconds": 0.5,
        "residual_medians_before": {"depth_m": 0.03, "keypoint_px": None},
        "residual_medians_after": {"depth_m": 0.004, "keypoint_px": None},
    }
    return Calibration(reference="a", cameras=cams, prior_source="scene", stats=stats)


def test_calibration_json_round_trip(tmp_path: Path) -> None:
    calib = make_calibration()
    doc = calib.to_json()
    assert doc["format"] == CALIBRATION_FORMAT
    assert set(doc["cameras"]["b"]) >= {"T_ref_cam", "sigma_rot_deg", "sigma_trans_m", "cov"}
    text = json.dumps(doc)  # plain JSON: no numpy objects left
    back = calibration_from_json(json.loads(text))
    assert back.reference == "a"
    assert back.prior_source == "scene"
    assert back.stats == calib.stats
    assert list(back.cameras) == ["a", "b", "c"]
    for cid, est in calib.cameras.items():
        got = back.cameras[cid]
        np.testing.assert_allclose(got.T_ref_cam, est.T_ref_cam, rtol=0, atol=1e-15)
        np.testing.assert_allclose(got.cov, est.cov, rtol=0, atol=1e-18)
        assert got.sigma_rot_deg == est.sigma_rot_deg
        assert got.sigma_trans_m == est.sigma_trans_m
    np.testing.assert_allclose(back.poses()["c"], calib.cameras["c"].T_ref_cam)
    assert not np.allclose(back.poses()["c"], np.eye(4))

    path = tmp_path / "cal.json"
    path.write_text(text)
    again = read_calibration(path)
    np.testing.assert_allclose(again.cameras["b"].T_ref_cam, calib.cameras["b"].T_ref_cam)


def test_calibration_null_sigma_reads_as_nan() -> None:
    # the command writes non-finite sigmas as null (JSON has no NaN); they must read back
    doc = json.loads(json.dumps(make_calibration().to_json()))
    doc["cameras"]["b"]["sigma_rot_deg"] = None
    doc["cameras"]["b"]["sigma_trans_m"] = None
    back = calibration_from_json(doc)
    assert math.isnan(back.cameras["b"].sigma_rot_deg) and math.isnan(back.cameras["b"].sigma_trans_m)
    assert back.cameras["c"].sigma_rot_deg == pytest.approx(0.03)


def test_read_calibration_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.json"
    with pytest.raises(SceneError, match="file not found") as info:
        read_calibration(path)
    assert str(path) in str(info.value)


def test_read_calibration_invalid_json(tmp_path: Path) -> None:
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(make_calibration().to_json())[:-7])
    with pytest.raises(SceneError, match="not valid JSON") as info:
        read_calibration(path)
    assert str(path) in str(info.value)


def _write_doc(tmp_path: Path, edit) -> Path:
    doc = json.loads(json.dumps(make_calibration().to_json()))
    edit(doc)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(doc))
    return path


def _scale(doc: dict, cid: str) -> None:
    T = np.array(doc["cameras"][cid]["T_ref_cam"])
    T[:3, :3] *= 1.01  # not a rotation any more
    doc["cameras"][cid]["T_ref_cam"] = T.tolist()


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda d: d.update(format="gmac-calibration/2"), "format"),
        (lambda d: d.pop("format"), "format"),
        (lambda d: _scale(d, "b"), "cameras.b.T_ref_cam"),
        (lambda d: d["cameras"]["c"].update(T_ref_cam=np.eye(3).tolist()), "cameras.c.T_ref_cam"),
        (lambda d: d["cameras"]["c"].pop("T_ref_cam"), "T_ref_cam"),
        (lambda d: d["cameras"]["b"].update(cov=np.eye(3).tolist()), "cameras.b.cov"),
        (lambda d: d["cameras"]["b"].update(cov="diagonal"), "cameras.b.cov"),
        (lambda d: d["cameras"]["a"].update(sigma_rot_deg="small"), "cameras.a.sigma_rot_deg"),
        (lambda d: d.update(cameras={}), "cameras"),
        (lambda d: d.pop("reference"), "reference"),
        (lambda d: d.update(stats=[1, 2]), "stats"),
    ],
)
def test_read_calibration_errors_name_the_field(tmp_path: Path, edit, expected: str) -> None:
    path = _write_doc(tmp_path, edit)
    with pytest.raises(SceneError) as info:
        read_calibration(path)
    msg = str(info.value)
    assert expected in msg
    assert str(path) in msg  # and the file
    assert "\n" not in msg


def test_read_calibration_non_rigid_pose_message(tmp_path: Path) -> None:
    path = _write_doc(tmp_path, lambda d: _scale(d, "c"))
    with pytest.raises(SceneError, match=r"cameras\.c\.T_ref_cam: expected a rotation"):
        read_calibration(path)
    # a small numerical drift from a rotation is still accepted
    path = _write_doc(tmp_path, lambda d: d["cameras"]["a"]["T_ref_cam"][0].__setitem__(0, 1.0 + 1e-9))
    assert read_calibration(path).cameras["a"].T_ref_cam[0, 0] == 1.0 + 1e-9
