"""Tests of ``gmac export`` (gmac_graph.io.export: every format read back to the calibration's poses,
the Rerun recording read back with rerun-sdk's own reader) and ``gmac report`` (gmac_graph.report:
the page, its plots checked for what they show, the numbers behind them, errors)."""

from __future__ import annotations

import json
import math
import re
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from gmac_graph.cli import main
from gmac_graph.geometry import invert, perturb, so3_exp
from gmac_graph.io.export import (
    EXPORT_FORMATS,
    ExportError,
    export_calibration,
    opencv_key,
    quaternion_from_rotation,
    rotation_from_quaternion,
)
from gmac_graph.io.scene import Calibration, CameraEstimate, Scene, SceneError, write_scene
from gmac_graph.report import parse_history, write_report
from gmac_graph.report.depth import RigDepth, before_poses, pooled
from gmac_graph.report.plotting import camera_color
from gmac_graph.report.rig import ellipse_axes, plot_plane
from gmac_graph.report.status import camera_status
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

TOL = 1e-9
PNGS = (
    "rig_3d.png",
    "rig_top.png",
    "status.png",
    "residuals.png",
    "reprojection.png",
    "pairs.png",
    "convergence.png",
    "timeline.png",
)
STATUS = {
    "c0": {"status": "ok", "weakest": {"kind": "rotation", "axis": [0, 2, 0], "sigma": 0.01}, "points": 900},
    "c1": {
        "status": "weak",
        "weakest": {"kind": "translation", "axis": [1, 0, 0], "sigma": 0.004, "eigenvalue": 1.6e-5},
        "points": 300,
        "pairs": ["c0"],
    },
    "c2": {
        "status": "unconstrained",
        "reason": "no data links it to the reference",
        "points": 0,
        "pairs": [],
    },
}


# --------------------------------------------------------------------------------------------
# fixtures


@cache
def small_rig() -> Scene:
    """A 3-camera synthetic rig at 160x120 (shared; never modified)."""
    return make_rig(SyntheticOptions(width=160, height=120, fx=130.0, n_cameras=3, n_frames=1, seed=1))


def make_calibration(
    scene: Scene, sigma_m: float = 0.002, prior: dict[str, Any] | None = None
) -> Calibration:
    """The scene's ground truth as a calibration with small covariances (none on the reference)."""
    assert scene.ground_truth is not None
    cams = {}
    for n, cid in enumerate(scene.camera_ids):
        s = 0.0 if cid == scene.reference else sigma_m * n
        cov = np.diag([1e-6, 1e-6, 1e-6, s**2, s**2, s**2])  # isotropic: a circle in any plane
        cams[cid] = CameraEstimate(
            T_ref_cam=scene.ground_truth[cid].copy(), sigma_rot_deg=0.05, sigma_trans_m=s, cov=cov
        )
    stats: dict[str, Any] = {
        "batches": 3,
        "iterations": 5,
        "events": [{"type": "camera_moved", "camera": "c2", "batch": 2}],
    }
    if prior is not None:
        stats["prior"] = {"source": "scene", "T_ref_cam": prior}
    return Calibration(reference=scene.reference, cameras=cams, prior_source="scene", stats=stats)


def perturbed(scene: Scene, rot_deg: float, trans_m: float = 0.0, seed: int = 0) -> dict[str, np.ndarray]:
    assert scene.ground_truth is not None
    rng = np.random.default_rng(seed)
    return {
        c: T.copy() if c == scene.reference else perturb(T, rot_deg, trans_m, rng)
        for c, T in scene.ground_truth.items()
    }


def make_history(scene: Scene, n: int = 3) -> list[dict[str, Any]]:
    """``n`` versions converging on the ground truth (errors and sigmas shrinking as 1/version)."""
    rng = np.random.default_rng(3)
    assert scene.ground_truth is not None
    out = []
    for v in range(1, n + 1):
        cams = {}
        for c, T in scene.ground_truth.items():
            T_est = T if c == scene.reference else perturb(T, 1.0 / v, 0.02 / v, rng)
            cams[c] = {"T_ref_cam": T_est.tolist(), "sigma_rot_deg": 0.1 / v, "sigma_trans_m": 0.01 / v}
        out.append({"version": v, "batch_index": v - 1, "created": 0.0, "cameras": cams})
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The small rig on disk with its calibration and history as JSON files."""
    root = tmp_path_factory.mktemp("rig")
    scene = small_rig()
    write_scene(scene, root / "scene")
    calib = make_calibration(scene, prior={k: v.tolist() for k, v in perturbed(scene, 2.0, 0.02).items()})
    (root / "calib.json").write_text(json.dumps(calib.to_json()))
    (root / "history.json").write_text(json.dumps({"versions": make_history(scene)}))
    return {
        "root": root,
        "scene": root / "scene",
        "calib": root / "calib.json",
        "history": root / "history.json",
    }


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])


# --------------------------------------------------------------------------------------------
# export: rotations


def test_quaternion_round_trip_including_near_half_turns() -> None:
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, math.pi, 30), [0.0, 1e-9, math.pi - 1e-9, math.pi, math.pi]])
    for ax, ang in zip(axes, angles, strict=False):
        R = so3_exp(ax * ang)
        q = quaternion_from_rotation(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(rotation_from_quaternion(q), R, atol=1e-12)


def test_quaternion_is_w_first() -> None:
    # 90 deg about z: w = cos 45, z = sin 45
    q = quaternion_from_rotation(so3_exp(np.array([0.0, 0.0, math.pi / 2])))
    np.testing.assert_allclose(q, [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], atol=1e-12)


# --------------------------------------------------------------------------------------------
# export: each format read back


def test_json_round_trip() -> None:
    scene = small_rig()
    calib = make_calibration(scene)
    doc = json.loads(export_calibration(calib, "json", scene))
    assert doc["reference"] == scene.reference
    assert list(doc["cameras"]) == scene.camera_ids
    for cid, est in calib.cameras.items():
        c = doc["cameras"][cid]
        np.testing.assert_allclose(c["T_ref_cam"], est.T_ref_cam, atol=TOL)
        np.testing.assert_allclose(np.array(c["T_cam_ref"]) @ est.T_ref_cam, np.eye(4), atol=TOL)
        np.testing.assert_allclose(c["K"], scene.camera(cid).K, atol=TOL)
        assert (c["width"], c["height"]) == (160, 120)
    # without a scene: poses only
    bare = json.loads(export_calibration(calib, "json"))
    assert "K" not in bare["cameras"]["c1"]


def test_opencv_yaml_reads_back_with_filestorage(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = files["root"] / "rig.yml"
    code, _, err = run_cli(
        [
            "export",
            str(files["calib"]),
            "--format",
            "opencv-yaml",
            "--scene",
            str(files["scene"]),
            "--out",
            str(out),
        ],
        capsys,
    )
    assert code == 0, err
    assert out.read_text().startswith("%YAML")
    scene = small_rig()
    assert scene.ground_truth is not None
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    try:
        assert fs.getNode("reference").string() == scene.reference
        node = fs.getNode("cameras")
        ids = [node.at(i).string() for i in range(node.size())]
        assert ids == scene.camera_ids
        for cid in ids:
            np.testing.assert_allclose(
                fs.getNode(f"{cid}_T_ref_cam").mat(), scene.ground_truth[cid], atol=TOL
            )
            np.testing.assert_allclose(fs.getNode(f"{cid}_K").mat(), scene.camera(cid).K, atol=TOL)
            np.testing.assert_array_equal(fs.getNode(f"{cid}_dist").mat(), np.zeros((1, 5)))
            size = fs.getNode(f"{cid}_image_size")
            assert [int(size.at(i).real()) for i in range(size.size())] == [160, 120]
    finally:
        fs.release()


def test_opencv_key_sanitizes_ids() -> None:
    assert opencv_key("c0") == "c0"
    assert opencv_key("cam.1") == "cam_1"
    assert opencv_key("0") == "_0"
    assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_-]*", opencv_key("-x.y"))


def parse_kalibr(text: str) -> dict[str, dict[str, Any]]:
    """A small reader for the camchain subset we write: ``camN:`` blocks of ``key: value`` lines,
    flow lists, and ``T_cn_cnm1`` as block-sequence rows."""
    cams: dict[str, dict[str, Any]] = {}
    cur: dict[str, Any] | None = None
    key = None
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        if not line.startswith(" "):
            cur = cams.setdefault(line.rstrip(":"), {})
            continue
        assert cur is not None
        body = line.strip()
        if body.startswith("- "):
            assert key is not None
            cur[key].append(json.loads(body[2:]))
            continue
        key, _, value = body.partition(":")
        value = value.strip()
        cur[key] = [] if not value else json.loads(value) if value.startswith("[") else value
    return cams


def test_kalibr_chain_reproduces_every_pose() -> None:
    scene = small_rig()
    calib = make_calibration(scene)
    cams = parse_kalibr(export_calibration(calib, "kalibr", scene))
    assert list(cams) == ["cam0", "cam1", "cam2"]
    T_ref_prev = np.eye(4)
    for n, cid in enumerate(scene.camera_ids):
        c = cams[f"cam{n}"]
        assert c["camera_model"] == "pinhole" and c["distortion_model"] == "radtan"
        assert c["intrinsics"] == [130.0, 130.0, 79.5, 59.5]
        assert c["distortion_coeffs"] == [0.0] * 4
        assert c["resolution"] == [160, 120]
        assert c["rostopic"] == f"/{cid}/image_raw"
        if n == 0:
            assert "T_cn_cnm1" not in c
            T_ref_n = np.eye(4)
        else:
            T_cn_cnm1 = np.array(c["T_cn_cnm1"])
            T_ref_n = T_ref_prev @ invert(T_cn_cnm1)
        np.testing.assert_allclose(T_ref_n, calib.cameras[cid].T_ref_cam, atol=TOL)
        T_ref_prev = T_ref_n


def test_colmap_rig_rebuilds_every_pose(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["export", str(files["calib"]), "--format", "colmap-rig"], capsys)
    assert code == 0, err
    rigs = json.loads(out)
    assert isinstance(rigs, list) and len(rigs) == 1
    entries = rigs[0]["cameras"]
    scene = small_rig()
    assert scene.ground_truth is not None
    assert [e["image_prefix"] for e in entries] == [f"{c}/" for c in scene.camera_ids]
    assert entries[0]["ref_sensor"] is True and "cam_from_rig_rotation" not in entries[0]
    for e, cid in zip(entries[1:], scene.camera_ids[1:], strict=True):
        T_cam_rig = np.eye(4)
        T_cam_rig[:3, :3] = rotation_from_quaternion(e["cam_from_rig_rotation"])
        T_cam_rig[:3, 3] = e["cam_from_rig_translation"]
        np.testing.assert_allclose(invert(T_cam_rig), scene.ground_truth[cid], atol=TOL)
        assert "camera_params" not in e  # no scene, no intrinsics


def test_colmap_rig_intrinsics_use_colmap_pixel_centres() -> None:
    scene = small_rig()
    doc = json.loads(export_calibration(make_calibration(scene), "colmap-rig", scene))
    cam = doc[0]["cameras"][1]
    assert cam["camera_model_name"] == "PINHOLE"
    assert cam["camera_params"] == [130.0, 130.0, 80.0, 60.0]  # cx, cy + 0.5


# --------------------------------------------------------------------------------------------
# export: errors


def test_export_errors_in_the_library() -> None:
    scene = small_rig()
    calib = make_calibration(scene)
    with pytest.raises(ExportError, match="unknown format"):
        export_calibration(calib, "yaml")
    for fmt in ("opencv-yaml", "kalibr"):
        with pytest.raises(ExportError, match="--scene"):
            export_calibration(calib, fmt)
    calib.cameras["cX"] = calib.cameras.pop("c2")
    for fmt in EXPORT_FORMATS:
        with pytest.raises(ExportError, match="cX"):
            export_calibration(calib, fmt, scene)


def test_export_cli_errors_exit_2_with_one_line(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    calib = str(files["calib"])
    code, out, err = run_cli(["export", calib, "--format", "bogus"], capsys)
    assert_one_line_error(code, err, "--format", "bogus")
    assert out == ""
    code, _, err = run_cli(["export", calib, "--format", "kalibr"], capsys)
    assert_one_line_error(code, err, "--scene")
    code, _, err = run_cli(["export", str(tmp_path / "missing.json"), "--format", "json"], capsys)
    assert_one_line_error(code, err, "missing.json")
    doc = json.loads(files["calib"].read_text())
    doc["cameras"]["other"] = doc["cameras"].pop("c1")
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps(doc))
    code, _, err = run_cli(["export", str(wrong), "--format", "json", "--scene", str(files["scene"])], capsys)
    assert_one_line_error(code, err, "--scene", "other")


# --------------------------------------------------------------------------------------------
# export: a Rerun recording


def read_rrd(path: Path) -> dict[str, dict[str, list[Any]]]:
    """Every entity of a .rrd file with its columns (rerun-sdk's own reader)."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list[Any]]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        cols = out.setdefault(chunk.entity_path, {})
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if ":" in name or name == "version":  # components and our timeline (not log_time)
                cols.setdefault(name, []).extend(rb.column(name).to_pylist())
    return out


def test_rerun_recording_holds_the_rig_frustums_and_clouds(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install 'gmac[rerun]')")
    out = tmp_path / "rig.rrd"
    argv = ["export", str(files["calib"]), "--format", "rerun", "--scene", str(files["scene"])]
    code, stdout, err = run_cli([*argv, "--out", str(out)], capsys)
    assert code == 0, err
    assert stdout.strip() == str(out) and out.stat().st_size > 10_000
    rec = read_rrd(out)
    scene = small_rig()
    assert scene.ground_truth is not None
    for cid in scene.camera_ids:
        T = rec[f"/world/{cid}"]
        R = np.array(T["Transform3D:mat3x3"][0][0]).reshape(3, 3).T  # column-major
        np.testing.assert_allclose(R, scene.ground_truth[cid][:3, :3], atol=1e-6)
        np.testing.assert_allclose(
            T["Transform3D:translation"][0][0], scene.ground_truth[cid][:3, 3], atol=1e-6
        )
        pin = rec[f"/world/{cid}/image"]
        assert pin["Pinhole:resolution"][0][0] == [160.0, 120.0]
        K = np.array(pin["Pinhole:image_from_camera"][0][0]).reshape(3, 3).T
        np.testing.assert_allclose(K, scene.camera(cid).K)
        pts = np.array(rec[f"/world/{cid}/points"]["Points3D:positions"][0])
        colors = rec[f"/world/{cid}/points"]["Points3D:colors"][0]
        # the cloud is camera cid's depth in its own frame: every point projects back inside its image
        assert len(pts) > 500 and len(colors) == len(pts)
        uv = pts[:, :2] / pts[:, 2:] * 130.0 + [79.5, 59.5]
        assert np.all((uv >= -0.5) & (uv <= [159.5, 119.5]))
        assert len(set(colors)) > 10  # coloured from the image, not one flat colour
    # the uncertainty: c2's sigma is twice c1's (2-sigma half sizes 4 and 8 mm), none on the reference
    half = {c: rec[f"/world/{c}/uncertainty"]["Ellipsoids3D:half_sizes"][0][0] for c in ("c0", "c1", "c2")}
    np.testing.assert_allclose(half["c1"], [0.004] * 3, rtol=1e-5)
    np.testing.assert_allclose(half["c2"], [0.008] * 3, rtol=1e-5)


def test_rerun_recording_of_a_stream_has_a_version_timeline(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install 'gmac[rerun]')")
    out = tmp_path / "stream.rrd"
    argv = ["export", str(files["calib"]), "--format", "rerun", "--history", str(files["history"])]
    code, _, err = run_cli([*argv, "--out", str(out)], capsys)
    assert code == 0, err
    cam = read_rrd(out)["/world/c1"]
    assert cam["version"] == [1, 2, 3, 4]  # three history versions, then the calibration
    hist = make_history(small_rig())
    np.testing.assert_allclose(
        cam["Transform3D:translation"][0][0],
        np.array(hist[0]["cameras"]["c1"]["T_ref_cam"])[:3, 3],
        atol=1e-6,
    )


def test_rerun_export_errors(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["export", str(files["calib"]), "--format", "rerun"], capsys)
    assert_one_line_error(code, err, "--out", ".rrd")
    code, _, err = run_cli(["export", str(files["calib"]), "--format", "json", "--history", "h.json"], capsys)
    assert_one_line_error(code, err, "--history", "rerun")


# --------------------------------------------------------------------------------------------
# report: helpers


def test_ellipse_grows_with_the_covariance() -> None:
    base = np.diag([1e-6, 1e-6, 1e-6, 1e-6, 4e-6, 9e-6])
    e1 = ellipse_axes(base)
    e4 = ellipse_axes(base * 4)
    # x-z plane: variances 1e-6 and 9e-6 -> 2-sigma semi-axes 2 mm and 6 mm
    assert e1["major_m"] == pytest.approx(0.006) and e1["minor_m"] == pytest.approx(0.002)
    assert e4["major_m"] == pytest.approx(2 * e1["major_m"]) and e4["minor_m"] == pytest.approx(0.004)
    assert abs(abs(e1["angle_deg"]) - 90) < 1e-6  # the major axis along z
    # the translation block is in camera axes: a camera turned 90 deg about y swaps x and z
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.0, math.pi / 2, 0.0]))
    er = ellipse_axes(base, T)
    assert er["major_m"] == pytest.approx(0.006)
    assert min(abs(er["angle_deg"]), abs(abs(er["angle_deg"]) - 180)) < 1e-6  # now along x
    nan = base.copy()
    nan[4, 4] = np.nan
    assert ellipse_axes(nan) is None


def test_plot_plane_prefers_the_largest_spread() -> None:
    assert plot_plane(np.array([[0, 0, 0], [1, 0.1, 0], [0, 0.1, 1.0]])) == (0, 2)
    assert plot_plane(np.array([[0, 0, 0], [1, 2, 0], [0.5, 1, 0.01]])) == (0, 1)


def test_pair_agreement_is_better_under_the_ground_truth() -> None:
    scene = small_rig()
    assert scene.ground_truth is not None
    rig = RigDepth(scene)
    gt, off = rig.pair_residuals(scene.ground_truth), rig.pair_residuals(perturbed(scene, 2.0))
    assert len(gt) == len(off) == 6  # every ordered pair of 3 cameras
    assert len(pooled(gt)) > 1000 and len(pooled(off)) > 100
    assert np.all(pooled(gt) < 0.10) and np.all(pooled(off) < 0.10)
    assert np.median(pooled(gt)) < 0.5 * np.median(pooled(off))


def test_pair_matrices_score_each_pair_better_under_the_ground_truth() -> None:
    scene = small_rig()
    assert scene.ground_truth is not None
    rig = RigDepth(scene)
    ids, D_gt, I_gt = rig.pair_matrices(scene.ground_truth)
    _, D_off, I_off = rig.pair_matrices(perturbed(scene, 0.5))
    assert ids == scene.camera_ids
    off_diagonal = ~np.eye(3, dtype=bool)
    for M in (D_gt, I_gt, D_off, I_off):
        assert np.isnan(np.diag(M)).all() and np.allclose(M[off_diagonal], M.T[off_diagonal])  # per pair
    # depth: every pair disagrees less under the truth; images: every pair agrees better
    assert np.all(D_gt[off_diagonal] < 0.5 * D_off[off_diagonal]), (D_gt, D_off)
    assert np.all(I_gt[off_diagonal] > 0.55) and np.all(I_gt[off_diagonal] > I_off[off_diagonal] + 0.05)


def test_pair_projection_lands_on_the_target_depth_under_the_truth() -> None:
    scene = small_rig()
    assert scene.ground_truth is not None
    _, _, q, d, ok = RigDepth(scene).project_pair("c0", "c1", scene.ground_truth)
    assert ok.sum() > 500 and np.all((q[ok] >= -1) & (q[ok] <= [160, 120]))
    assert np.median(d[ok]) < 0.03


def test_before_poses_sources() -> None:
    scene = small_rig()
    prior = {k: v.tolist() for k, v in perturbed(scene, 1.0).items()}
    poses, note = before_poses(make_calibration(scene, prior=prior), scene)
    assert poses is not None and "stats.prior" in note
    np.testing.assert_allclose(poses["c1"], prior["c1"])
    poses, note = before_poses(make_calibration(scene), scene)
    assert poses is not None and "scene's priors" in note
    poses, note = before_poses(make_calibration(scene), None)
    assert poses is None and "no 'before'" in note


def test_parse_history_names_the_bad_entry() -> None:
    hist = make_history(small_rig())
    assert [v["version"] for v in parse_history({"versions": hist[::-1]})] == [1, 2, 3]
    hist[1]["cameras"]["c1"]["T_ref_cam"] = [[1, 2], [3, 4]]
    with pytest.raises(SceneError, match=r"versions\[1\]\.cameras\.c1\.T_ref_cam"):
        parse_history(hist, "h.json")
    with pytest.raises(SceneError, match="expected a JSON list"):
        parse_history({"something": 1})
    hist = make_history(small_rig())
    hist[0]["cameras"]["c2"]["sigma_trans_m"] = "small"
    with pytest.raises(SceneError, match=r"versions\[0\]\.cameras\.c2\.sigma_trans_m: expected a number"):
        parse_history(hist)


def test_camera_status_reads_what_is_there() -> None:
    calib = make_calibration(small_rig())
    assert camera_status(calib) is None  # not every calibration has one yet
    calib.stats["camera_status"] = STATUS
    st = camera_status(calib)
    assert st is not None
    assert st["c0"] == {
        "status": "ok",
        "reason": None,
        "help": None,
        "kind": "rotation",
        "axis": [0.0, 1.0, 0.0],
        "sigma": 0.01,
        "points": 900,
        "pairs": [],
        "rotation": None,
        "translation": None,
    }
    assert st["c1"]["sigma"] == pytest.approx(4.0) and st["c1"]["pairs"] == ["c0"]  # m -> mm
    assert st["c2"]["axis"] is None and st["c2"]["sigma"] is None and st["c2"]["kind"] is None
    assert st["c2"]["reason"] == "no data links it to the reference"
    # the solve's own entries also carry both weakest directions: each gets its 1-sigma
    real = {"status": "ok", "rotation": {"sigma_deg": 0.005}, "translation": {"sigma_m": 0.0003}}
    calib.stats["camera_status"] = {"c1": real}
    st = camera_status(calib)
    assert st is not None and st["c1"]["rotation"] == 0.005 and st["c1"]["translation"] == pytest.approx(0.3)


# --------------------------------------------------------------------------------------------
# report: the page and what its pictures show


def color_pixels(img: np.ndarray, rgb: tuple[float, ...], tol: int = 40) -> int:
    """Pixels of a BGR image within ``tol`` of a matplotlib colour."""
    bgr = np.array([rgb[2], rgb[1], rgb[0]]) * 255
    return int((np.abs(img.astype(np.int64) - bgr).max(axis=2) < tol).sum())


def read_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    assert img.shape[0] >= 200 and img.shape[1] >= 500, (path, img.shape)
    # not blank: a good part of the picture is not the white background
    assert (img.min(axis=2) < 230).mean() > 0.01, path
    return img


def test_report_writes_every_plot_and_the_page(tmp_path: Path) -> None:
    scene = small_rig()
    calib = make_calibration(scene, prior={k: v.tolist() for k, v in perturbed(scene, 2.0).items()})
    calib.stats["camera_status"] = STATUS
    index = write_report(calib.to_json(), tmp_path / "rep", scene, make_history(scene))
    assert index == tmp_path / "rep" / "index.html"
    page = index.read_text()
    for name in PNGS:
        read_png(index.parent / name)
        assert f'src="{name}"' in page
    # the rig pictures draw every camera in its colour, and nothing in a colour no camera has
    for name in ("rig_3d.png", "rig_top.png"):
        img = read_png(index.parent / name)
        for n in range(3):
            assert color_pixels(img, camera_color(n)) > 40, (name, n)
        assert color_pixels(img, camera_color(4)) < 5, name
    # the status chart: a green, an orange bar (c2 has no sigma: no bar), no red
    status = read_png(index.parent / "status.png")
    assert color_pixels(status, (0.17, 0.63, 0.17)) > 500 and color_pixels(status, (1.0, 0.5, 0.05)) > 500
    assert color_pixels(status, (0.84, 0.15, 0.16)) < 5
    for cid in scene.camera_ids:
        assert cid in page
    assert "scene" in page and "camera_moved" in page
    assert "unconstrained (no data links it to the reference)" in page
    summary = json.loads((index.parent / "summary.json").read_text())
    med = summary["residual_median_mm"]
    assert med["calibration"] < 0.5 * med["before"]
    assert summary["before_source"] == "the calibration's stats.prior.T_ref_cam"
    assert sorted(summary["images"]) == sorted(PNGS)
    # the ellipses follow the covariances: c2's sigma is twice c1's
    ell = summary["ellipses"]
    assert ell["c1"]["major_m"] == pytest.approx(2 * 0.002)
    assert ell["c2"]["major_m"] == pytest.approx(2 * ell["c1"]["major_m"])
    pairs = {(p["source"], p["target"]): p for p in summary["pairs"]}
    assert len(pairs) == 6 and all(p["median_mm"] < 20 and p["compared"] > 1000 for p in pairs.values())
    matrix = summary["pair_matrix"]
    assert matrix["cameras"] == scene.camera_ids and matrix["image_agreement"][0][1] > 0.55
    assert summary["camera_status"]["c1"]["status"] == "weak"


def test_report_without_scene_status_or_priors(tmp_path: Path) -> None:
    scene = small_rig()
    calib = make_calibration(scene)
    index = write_report(calib, tmp_path / "bare")
    names = sorted(p.name for p in index.parent.glob("*.png"))
    assert names == ["rig_3d.png", "rig_top.png"]
    page = index.read_text()
    assert "No scene given" in page and "no camera_status" in page
    # a scene without priors: the 'before' series is skipped and the page says so
    bare = Scene(
        reference=scene.reference,
        depth_scale=scene.depth_scale,
        cameras=scene.cameras,
        frames=scene.frames,
        ground_truth=scene.ground_truth,
    )
    index = write_report(calib, tmp_path / "nopriors", bare)
    summary = json.loads((index.parent / "summary.json").read_text())
    assert list(summary["residual_median_mm"]) == ["calibration"]
    assert "no &#x27;before&#x27; series" in index.read_text()


def test_report_unknown_covariance_draws_no_ellipse(tmp_path: Path) -> None:
    scene = small_rig()
    doc = make_calibration(scene).to_json()
    doc["cameras"]["c1"]["cov"] = [[None] * 6 for _ in range(6)]
    index = write_report(doc, tmp_path / "nan")
    summary = json.loads((index.parent / "summary.json").read_text())
    assert summary["ellipses"]["c1"] is None and summary["ellipses"]["c2"] is not None


def test_report_cli(files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli-report"
    argv = ["report", str(files["calib"]), "--scene", str(files["scene"]), "--history", str(files["history"])]
    code, stdout, err = run_cli([*argv, "--out", str(out)], capsys)
    assert code == 0, err
    assert stdout.strip() == str(out / "index.html")
    assert all((out / name).is_file() for name in PNGS if name != "status.png")
    # the CLI loads the scene's images: the image agreement is there
    image = np.array(
        json.loads((out / "summary.json").read_text())["pair_matrix"]["image_agreement"], dtype=float
    )
    assert np.all(image[~np.eye(3, dtype=bool)] > 0.55)


def test_report_cli_errors_exit_2_with_one_line(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "r")
    code, _, err = run_cli(["report", str(tmp_path / "nope.json"), "--out", out], capsys)
    assert_one_line_error(code, err, "nope.json")
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code, _, err = run_cli(["report", str(files["calib"]), "--out", str(blocker / "sub")], capsys)
    assert_one_line_error(code, err, "--out", "a-file")
    code, _, err = run_cli(["report", str(files["calib"]), "--out", str(blocker)], capsys)
    assert_one_line_error(code, err, "--out", "a-file")
    bad = tmp_path / "hist.json"
    bad.write_text("[{not json")
    code, _, err = run_cli(["report", str(files["calib"]), "--history", str(bad), "--out", out], capsys)
    assert_one_line_error(code, err, "--history", "hist.json")
    bad.write_text(json.dumps([{"version": 1, "cameras": {"c1": {"T_ref_cam": "eye"}}}]))
    code, _, err = run_cli(["report", str(files["calib"]), "--history", str(bad), "--out", out], capsys)
    assert_one_line_error(code, err, "hist.json", "versions[0].cameras.c1.T_ref_cam")
    code, _, err = run_cli(
        ["report", str(files["calib"]), "--history", str(tmp_path / "none.json"), "--out", out], capsys
    )
    assert_one_line_error(code, err, "--history", "none.json")
