"""Tests of the ``gmac`` command (gmac_graph.cli): error handling (exit status 2 and one stderr
line naming the culprit), the calibration document it writes, and ``gmac evaluate``."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from gmac_graph.cli import main
from gmac_graph.io.scene import CALIBRATION_FORMAT, Scene, load_scene, write_scene
from gmac_graph.measure.metrics import depth_disagreement, image_agreement, pose_errors
from gmac_graph.options import SolveOptions
from gmac_graph.rig import batch_from_scene
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig
from tests import data

SEG_A_NAME = "tum_fr3_cabinet/seg_a"
SEG_A = data.scene_dir(SEG_A_NAME) or data.SHIPPED[SEG_A_NAME]  # real data: tests/data.py
GMAC = Path(sys.executable).parent / "gmac"

needs_seg_a = data.needs(SEG_A_NAME)
needs_script = pytest.mark.skipif(
    not GMAC.is_file(), reason=f"console script {GMAC} not installed (pip install -e . into the venv)"
)


# --------------------------------------------------------------------------------------------
# helpers


@cache
def small_rig() -> Scene:
    """A small valid synthetic scene (shared; never modified)."""
    return make_rig(SyntheticOptions(width=160, height=120, fx=130.0, n_cameras=3, n_frames=1, seed=1))


def write_valid(tmp_path: Path) -> Path:
    """Write the small synthetic scene to ``tmp_path/scene`` and return the folder."""
    root = tmp_path / "scene"
    write_scene(small_rig(), root)
    return root


def edit_json(path: Path, edit: Callable[[Any], Any]) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def run_main(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(capsys: pytest.CaptureFixture[str], command: str, *argv: str | Path) -> str:
    """Run ``gmac COMMAND ARGV`` in-process; assert exit status 2, nothing on stdout and exactly
    one ``gmac COMMAND: error: ...`` line on stderr, and return that line's message."""
    code, out, err = run_main(capsys, command, *argv)
    assert code == 2, f"exit status {code}, stderr {err!r}"
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, f"expected one stderr line, got {lines!r}"
    assert err.endswith("\n")
    prefix = f"gmac {command}: error: "
    assert lines[0].startswith(prefix), lines[0]
    assert "Traceback" not in err
    return lines[0][len(prefix) :]


def gt_calibration(scene: Scene, cameras: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    poses = cameras if cameras is not None else scene.ground_truth
    assert poses is not None
    return {
        "format": CALIBRATION_FORMAT,
        "reference": scene.reference,
        "cameras": {cid: {"T_ref_cam": T.tolist()} for cid, T in poses.items()},
        "prior_source": "test",
        "stats": {},
    }


# --------------------------------------------------------------------------------------------
# gmac calibrate: bad input


def test_valid_small_scene_loads(tmp_path: Path) -> None:
    # the starting point of every broken scene below is itself valid
    scene = load_scene(write_valid(tmp_path))
    assert scene.camera_ids == ["c0", "c1", "c2"]
    assert scene.priors is not None


def test_missing_scene_dir(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    msg = one_error_line(capsys, "calibrate", tmp_path / "no_such_scene")
    assert "no_such_scene" in msg
    assert "not found" in msg and "scene.json" in msg


def test_missing_scene_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    (root / "scene.json").unlink()
    msg = one_error_line(capsys, "calibrate", root)
    assert str(root / "scene.json") in msg
    assert "not found" in msg


def test_missing_image_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    (root / "color" / "000_c1.png").unlink()
    msg = one_error_line(capsys, "calibrate", root)
    assert "frames[0].images.c1" in msg
    assert "000_c1.png" in msg and "not found" in msg


def test_undecodable_image(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    (root / "color" / "000_c2.png").write_bytes(b"not a png at all")
    msg = one_error_line(capsys, "calibrate", root)
    assert "frames[0].images.c2" in msg and "decode" in msg


def test_image_of_the_wrong_size(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    img = small_rig().frames[0].images["c1"]
    assert cv2.imwrite(str(root / "color" / "000_c1.png"), cv2.resize(img, (80, 60)))
    msg = one_error_line(capsys, "calibrate", root)
    assert "frames[0].images.c1" in msg and "80x60" in msg and "160x120" in msg


@pytest.mark.parametrize("kind", ["images", "depths"])
def test_unknown_camera_in_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d["frames"][0][kind].update(cam9=f"{kind}/x.png"))
    msg = one_error_line(capsys, "calibrate", root)
    assert f"frames[0].{kind}.cam9" in msg
    assert "unknown camera id" in msg


def test_unknown_camera_in_priors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d["priors"].update(cam9=np.eye(4).tolist()))
    msg = one_error_line(capsys, "calibrate", root)
    assert "priors.cam9" in msg and "unknown camera id" in msg


def test_prior_missing_for_a_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d["priors"].pop("c2"))
    msg = one_error_line(capsys, "calibrate", root, "--prior", "scene")
    assert "priors" in msg and "c2" in msg


def test_prior_not_rigid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d["priors"].update(c1=(np.eye(4) * 2).tolist()))
    msg = one_error_line(capsys, "calibrate", root)
    assert "priors.c1" in msg and "rotation" in msg


def test_K_not_3x3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d["cameras"][1].update(K=[[130.0, 0.0], [0.0, 130.0]]))
    msg = one_error_line(capsys, "calibrate", root)
    assert "cameras[1].K" in msg and "c1" in msg
    assert "3x3" in msg


def test_K_singular(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    K = [[130.0, 0.0, 79.5], [0.0, 0.0, 59.5], [0.0, 0.0, 1.0]]  # fy = 0
    edit_json(root / "scene.json", lambda d: d["cameras"][2].update(K=K))
    msg = one_error_line(capsys, "calibrate", root)
    assert "cameras[2].K" in msg and "c2" in msg
    assert "singular" in msg


def test_K_not_numeric(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d["cameras"][0].update(K="identity"))
    msg = one_error_line(capsys, "calibrate", root)
    assert "cameras[0].K" in msg


def test_dist_not_numeric(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d["cameras"][0].update(dist=["a", "b", "c", "d", "e"]))
    msg = one_error_line(capsys, "calibrate", root)
    assert "cameras[0].dist" in msg


def test_depth_of_the_wrong_size(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    raw = cv2.imread(str(root / "depth" / "000_c2.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (120, 160)
    small = cv2.resize(raw, (80, 60), interpolation=cv2.INTER_NEAREST)
    assert cv2.imwrite(str(root / "depth" / "000_c2.png"), small)
    msg = one_error_line(capsys, "calibrate", root)
    assert "frames[0].depths.c2" in msg
    assert "80x60" in msg and "160x120" in msg


def test_depth_8bit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    raw = cv2.imread(str(root / "depth" / "000_c1.png"), cv2.IMREAD_UNCHANGED)
    assert cv2.imwrite(str(root / "depth" / "000_c1.png"), (raw // 256).astype(np.uint8))
    assert cv2.imread(str(root / "depth" / "000_c1.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint8
    msg = one_error_line(capsys, "calibrate", root)
    assert "frames[0].depths.c1" in msg and "000_c1.png" in msg
    assert "16-bit" in msg and "uint8" in msg


def test_depth_colour(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d["frames"][0]["depths"].update(c0="color/000_c0.png"))
    msg = one_error_line(capsys, "calibrate", root)
    assert "frames[0].depths.c0" in msg and "3 channel" in msg


def test_depth_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    (root / "depth" / "000_c0.png").unlink()
    msg = one_error_line(capsys, "calibrate", root)
    assert "frames[0].depths.c0" in msg and "not found" in msg


def test_single_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)

    def keep_c0(d: dict[str, Any]) -> None:
        d["cameras"] = d["cameras"][:1]
        for fr in d["frames"]:
            fr["images"] = {"c0": fr["images"]["c0"]}
            fr["depths"] = {"c0": fr["depths"]["c0"]}
        d["priors"] = {"c0": d["priors"]["c0"]}
        d["ground_truth"] = {"c0": d["ground_truth"]["c0"]}

    edit_json(root / "scene.json", keep_c0)
    msg = one_error_line(capsys, "calibrate", root)
    assert "cameras" in msg and "at least 2" in msg and "got 1" in msg


def test_malformed_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    text = (root / "scene.json").read_text()
    (root / "scene.json").write_text(text[: len(text) // 2])
    msg = one_error_line(capsys, "calibrate", root)
    assert str(root / "scene.json") in msg and "not valid JSON" in msg


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda d: d.update(format="gmac-scene/0"), "format"),
        (lambda d: d.pop("cameras"), "cameras"),
        (lambda d: d.update(reference="c9"), "reference"),
        (lambda d: d.update(depth_scale=0), "depth_scale"),
        (lambda d: d.update(frames={}), "frames"),
        (lambda d: d["cameras"][1].update(height=-3), "cameras[1].height"),
        (lambda d: d["frames"][0].update(t="noon"), "frames[0].t"),
    ],
)
def test_other_scene_fields(tmp_path: Path, capsys: pytest.CaptureFixture[str], edit, expected: str) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", edit)
    assert expected in one_error_line(capsys, "calibrate", root)


def test_no_priors_with_prior_scene(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d.pop("priors"))
    msg = one_error_line(capsys, "calibrate", root, "--prior", "scene")
    assert "priors" in msg and "--prior scene" in msg
    # the default prior (features) needs none
    out = tmp_path / "cal.json"
    assert main(["calibrate", str(root), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["prior_source"] == "features" and doc["stats"]["prior"]["source"] == "features"


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--lambda", "-1"], "--lambda"),
        (["--lambda", "nan"], "--lambda"),
        (["--points", "3"], "--points"),
        (["--no-rc", "--no-mc", "--no-kp"], "--no-rc"),
    ],
)
def test_bad_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], expected: str
) -> None:
    root = write_valid(tmp_path)
    msg = one_error_line(capsys, "calibrate", root, *args)
    assert msg.startswith(expected)


def test_out_in_missing_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    out = tmp_path / "no_such_dir" / "cal.json"
    msg = one_error_line(capsys, "calibrate", root, "--out", out)
    assert "--out" in msg and str(out) in msg
    assert not out.exists()


def test_argparse_usage_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["calibrate", str(tmp_path), "--prior", "telepathy"])
    assert info.value.code == 2
    assert "--prior" in capsys.readouterr().err


@needs_script
def test_console_script_error(tmp_path: Path) -> None:
    r = subprocess.run(
        [str(GMAC), "calibrate", str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 2
    assert r.stdout == ""
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("gmac calibrate: error: ")
    assert "nowhere" in lines[0]


def test_calibrate_loads_neither_the_engine_nor_the_network_priors_nor_the_report(tmp_path: Path) -> None:
    """``gmac calibrate`` (batch, scene prior) in a fresh interpreter: the modules it never uses
    stay unloaded (issue 19: their imports cost every command), and it still writes a calibration."""
    root = write_valid(tmp_path)
    out = tmp_path / "calibration.json"
    code = (
        "import sys, json\n"
        "from service.cli import main\n"
        f"rc = main(['calibrate', {str(root)!r}, '--prior', 'scene', '--out', {str(out)!r}])\n"
        "print(json.dumps([rc, sorted(m for m in sys.modules if m.startswith('gmac_graph'))]))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rc, loaded = json.loads(r.stdout.splitlines()[-1])
    assert rc in (0, 3)  # 3: a camera of the tiny rig may be weak or unconstrained; still written
    assert json.loads(out.read_text())["format"] == CALIBRATION_FORMAT
    assert "gmac_graph.solve.batch" in loaded  # what it did use
    unwanted = (
        "gmac_graph.solve.engine",
        "gmac_graph.solve.motion",  # the moving rig's solve, loaded only for a moving rig
        "gmac_graph.solve.motion_stream",
        "gmac_graph.measure.metrics",  # gmac evaluate's
        "gmac_graph.priors.vggt",
        "gmac_graph.priors.mapanything",
    )
    assert not [m for m in loaded if m in unwanted or m.startswith("gmac_graph.report")]


# --------------------------------------------------------------------------------------------
# gmac evaluate on the small scene


def test_evaluate_ground_truth_scores_zero(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(gt_calibration(small_rig())))
    code, out, err = run_main(capsys, "evaluate", root, cal, "--json")
    assert (code, err) == (0, "")
    report = json.loads(out)
    assert set(report["cameras"]) == {"c1", "c2"}
    assert report["mean_rot_deg"] == pytest.approx(0.0, abs=1e-6)
    assert report["mean_trans_mm"] == pytest.approx(0.0, abs=1e-6)
    dd = report["depth_disagreement_mm"]
    assert dd["calibration"] == pytest.approx(dd["ground_truth"])
    assert 0.0 < dd["ground_truth"] < 20.0


def test_evaluate_prior_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # priors are perturbed by exactly 1.1 deg and 50 mm from the truth (SyntheticOptions defaults)
    scene = small_rig()
    assert scene.priors is not None
    root = write_valid(tmp_path)
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(gt_calibration(scene, scene.priors)))
    code, out, _ = run_main(capsys, "evaluate", root, cal, "--json")
    assert code == 0
    report = json.loads(out)
    for cid in ("c1", "c2"):
        assert report["cameras"][cid]["rot_deg"] == pytest.approx(1.1, abs=1e-6)
        assert report["cameras"][cid]["trans_mm"] == pytest.approx(50.0, abs=1e-6)
    dd = report["depth_disagreement_mm"]
    assert dd["calibration"] > dd["ground_truth"]


def test_evaluate_unknown_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = small_rig()
    root = write_valid(tmp_path)
    doc = gt_calibration(scene)
    doc["cameras"]["cam7"] = {"T_ref_cam": np.eye(4).tolist()}
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(doc))
    msg = one_error_line(capsys, "evaluate", root, cal)
    assert str(cal) in msg and "cam7" in msg and "unknown camera" in msg


def test_evaluate_calibration_without_reference(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = small_rig()
    assert scene.ground_truth is not None
    root = write_valid(tmp_path)
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(gt_calibration(scene, {"c1": scene.ground_truth["c1"]})))
    msg = one_error_line(capsys, "evaluate", root, cal)
    assert str(cal) in msg and "c0" in msg and "reference" in msg


def test_evaluate_missing_calibration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    msg = one_error_line(capsys, "evaluate", root, tmp_path / "absent.json")
    assert "absent.json" in msg and "not found" in msg


def test_evaluate_bad_calibration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    cal = tmp_path / "cal.json"
    doc = gt_calibration(small_rig())
    doc["cameras"]["c1"]["cov"] = [["x"] * 6] * 6
    cal.write_text(json.dumps(doc))
    assert "cameras.c1.cov" in one_error_line(capsys, "evaluate", root, cal)
    doc["format"] = "gmac-scene/1"
    cal.write_text(json.dumps(doc))
    assert "format" in one_error_line(capsys, "evaluate", root, cal)


def test_evaluate_scene_without_ground_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    edit_json(root / "scene.json", lambda d: d.pop("ground_truth"))
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(gt_calibration(small_rig())))
    msg = one_error_line(capsys, "evaluate", root, cal)
    assert "ground_truth" in msg


# --------------------------------------------------------------------------------------------
# end to end on the real TUM scene


@pytest.fixture(scope="module")
def seg_a_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``gmac calibrate SEG_A --out FILE`` once, through the installed console script."""
    data.require(SEG_A_NAME)
    if not GMAC.is_file():
        pytest.skip(f"console script {GMAC} not installed")
    out = tmp_path_factory.mktemp("seg_a") / "calibration.json"
    r = subprocess.run(
        [str(GMAC), "calibrate", str(SEG_A), "--prior", "scene", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""  # the document went to --out
    return {"path": out, "doc": json.loads(out.read_text()), "stderr": r.stderr}


@needs_seg_a
def test_e2e_document(seg_a_run: dict[str, Any]) -> None:
    doc = seg_a_run["doc"]
    scene = load_scene(SEG_A, load_images=False)
    assert doc["format"] == "gmac-calibration/1"
    assert doc["reference"] == scene.reference == "f0001"
    assert doc["prior_source"] == "scene"
    assert list(doc["cameras"]) == scene.camera_ids
    for cid, est in doc["cameras"].items():
        T = np.array(est["T_ref_cam"], dtype=np.float64)
        assert T.shape == (4, 4)
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
        cov = np.array(est["cov"], dtype=np.float64)
        assert cov.shape == (6, 6) and np.all(np.isfinite(cov))
        np.testing.assert_allclose(cov, cov.T, rtol=0, atol=1e-15)
        eig = np.linalg.eigvalsh(cov)
        assert eig.min() >= -1e-12 * max(eig.max(), 1e-30)
        # the sigmas are those of the covariance (largest axis of each block)
        srot = math.degrees(math.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0)))
        strans = math.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:]).max(), 0.0))
        assert est["sigma_rot_deg"] == pytest.approx(srot, rel=1e-6)
        assert est["sigma_trans_m"] == pytest.approx(strans, rel=1e-6)
        if cid == scene.reference:
            np.testing.assert_allclose(T, np.eye(4), atol=1e-9)
        else:
            assert math.isfinite(est["sigma_rot_deg"]) and est["sigma_rot_deg"] > 0
            assert math.isfinite(est["sigma_trans_m"]) and est["sigma_trans_m"] > 0
            # 1-sigma: small for a well-constrained TUM pair, not wildly over/under-confident
            assert est["sigma_rot_deg"] < 1.0 and est["sigma_trans_m"] < 0.05
            assert np.linalg.norm(T[:3, 3]) > 0.05  # really moved from the reference


@needs_seg_a
def test_e2e_stats(seg_a_run: dict[str, Any]) -> None:
    stats = seg_a_run["doc"]["stats"]
    for key in ("batches", "factors", "iterations", "final_error", "seconds"):
        assert key in stats, key
    assert isinstance(stats["batches"], int) and stats["batches"] >= 1
    factors = stats["factors"]
    total = (
        sum(v for v in factors.values() if isinstance(v, int | float))
        if isinstance(factors, dict)
        else factors
    )
    assert total > 0
    assert isinstance(stats["iterations"], int) and stats["iterations"] >= 1
    assert math.isfinite(stats["final_error"]) and stats["final_error"] >= 0
    assert math.isfinite(stats["seconds"]) and 0 < stats["seconds"] < 300
    before, after = stats["residual_medians_before"], stats["residual_medians_after"]
    assert set(before) == set(after)
    assert 0 < after["depth_m"] < before["depth_m"]
    assert after["depth_m"] < 0.02  # a few millimetres once calibrated


@needs_seg_a
def test_e2e_a_rig_misregistered_throughout_publishes_its_jackknife(
    seg_a_run: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """TUM's frames are misregistered rig-wide (depth to colour, 1.4-2 px): the images' verdict says
    so, and by default every covariance is raised to the leave-one-camera-out jackknife's (what the
    residuals cannot show), reported beside each sigma; ``--no-jackknife`` publishes the model's."""
    doc = seg_a_run["doc"]
    stats = doc["stats"]
    status = stats["camera_status"]
    assert any(e.get("evidence", {}).get("confounded") for e in status.values())
    unc = stats["uncertainty"]
    assert "misregistered throughout" in unc["jackknife_why"]
    spread = unc["jackknife"]
    others = [c for c in doc["cameras"] if c != doc["reference"]]
    assert sorted(spread) == sorted(others)
    raised = 0.0
    for c in others:
        cam = doc["cameras"][c]
        assert cam["sigma_rot_deg"] >= spread[c]["rot_deg"] * (1 - 1e-9)
        assert 1000.0 * cam["sigma_trans_m"] >= spread[c]["trans_mm"] * (1 - 1e-9)
        raised = max(raised, 1000.0 * cam["sigma_trans_m"] / spread[c]["sigma_trans_mm_before"])
    assert raised > 1.5  # the jackknife is larger than the model somewhere (seg_a's f0006: 4.5x)
    out = Path(seg_a_run["path"]).with_name("model.json")
    assert main(["calibrate", str(SEG_A), "--prior", "scene", "--no-jackknife", "--out", str(out)]) == 0
    capsys.readouterr()
    model = json.loads(out.read_text())
    assert "jackknife" not in model["stats"].get("uncertainty", {})
    for c in others:
        got = 1000.0 * model["cameras"][c]["sigma_trans_m"]
        assert got == pytest.approx(spread[c]["sigma_trans_mm_before"], rel=1e-6)
        np.testing.assert_allclose(
            model["cameras"][c]["T_ref_cam"], doc["cameras"][c]["T_ref_cam"], atol=1e-9
        )


@needs_seg_a
def test_e2e_accuracy(seg_a_run: dict[str, Any]) -> None:
    doc = seg_a_run["doc"]
    scene = load_scene(SEG_A, load_images=False)
    assert scene.ground_truth is not None and scene.priors is not None
    est = {cid: np.array(c["T_ref_cam"]) for cid, c in doc["cameras"].items()}
    errs = pose_errors(scene.ground_truth, est, scene.reference)
    assert set(errs.trans_mm) == set(scene.camera_ids) - {scene.reference}
    # the motion capture is itself about 1 cm off and is not the depth or image optimum (README):
    # it bounds a gross failure only; the depth agreement below judges the result
    assert errs.mean_trans_mm < 30.0
    assert max(errs.rot_deg.values()) < 3.0
    prior_errs = pose_errors(scene.ground_truth, scene.priors, scene.reference)
    assert errs.mean_trans_mm < prior_errs.mean_trans_mm  # the calibration improved on its start

    batch = batch_from_scene(scene, SolveOptions())
    ids = scene.camera_ids
    dd_gt = depth_disagreement(batch.K, batch.depths, [scene.ground_truth[c] for c in ids])
    dd_est = depth_disagreement(batch.K, batch.depths, [est[c] for c in ids])
    dd_prior = depth_disagreement(batch.K, batch.depths, [scene.priors[c] for c in ids])
    assert math.isfinite(dd_gt) and math.isfinite(dd_est)
    assert dd_est < dd_gt < dd_prior


@needs_seg_a
def test_e2e_never_reads_ground_truth(
    seg_a_run: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    copy = tmp_path / "seg_a_no_gt"
    shutil.copytree(SEG_A, copy)
    edit_json(copy / "scene.json", lambda d: d.pop("ground_truth"))
    assert load_scene(copy, load_images=False).ground_truth is None
    out = tmp_path / "cal.json"
    code, stdout, err = run_main(capsys, "calibrate", copy, "--prior", "scene", "--out", out)  # in-process
    # the same result and the same warnings (the verdict's, gmac_graph.solve.status) as with it
    assert (code, stdout, err) == (0, "", seg_a_run["stderr"])
    doc = json.loads(out.read_text())
    ref = seg_a_run["doc"]
    assert list(doc["cameras"]) == list(ref["cameras"])
    for cid in ref["cameras"]:
        np.testing.assert_allclose(
            np.array(doc["cameras"][cid]["T_ref_cam"]), np.array(ref["cameras"][cid]["T_ref_cam"]), atol=1e-9
        )


@needs_seg_a
def test_e2e_evaluate_table(seg_a_run: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_main(capsys, "evaluate", SEG_A, seg_a_run["path"])
    assert (code, err) == (0, "")
    lines = out.splitlines()
    assert lines[0].split()[0] == "camera"
    rows = {ln.split()[0]: ln.split()[1:] for ln in lines[1:] if ln.split() and ln.split()[0].startswith("f")}
    assert set(rows) == {"f0002", "f0003", "f0004", "f0005", "f0006"}
    mean = [ln for ln in lines if ln.startswith("mean")]
    assert len(mean) == 1
    rot, trans = (float(x) for x in mean[0].split()[1:3])
    scene = load_scene(SEG_A, load_images=False)
    assert scene.ground_truth is not None
    est = {cid: np.array(c["T_ref_cam"]) for cid, c in seg_a_run["doc"]["cameras"].items()}
    errs = pose_errors(scene.ground_truth, est, scene.reference)
    assert rot == pytest.approx(errs.mean_rot_deg, abs=1e-3)
    assert trans == pytest.approx(errs.mean_trans_mm, abs=1e-2)
    per_cam = [float(v[1]) for v in rows.values()]
    assert trans == pytest.approx(float(np.mean(per_cam)), abs=0.02)
    assert any("depth disagreement" in ln for ln in lines)


@needs_seg_a
@needs_script
def test_e2e_evaluate_json(seg_a_run: dict[str, Any]) -> None:
    r = subprocess.run(
        [str(GMAC), "evaluate", str(SEG_A), str(seg_a_run["path"]), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert set(report["cameras"]) == {"f0002", "f0003", "f0004", "f0005", "f0006"}
    trans = [c["trans_mm"] for c in report["cameras"].values()]
    assert report["mean_trans_mm"] == pytest.approx(float(np.mean(trans)))
    assert 0 < report["mean_trans_mm"] < 30.0  # the motion capture bounds a gross failure only
    assert 0 < report["mean_rot_deg"] < 3.0
    dd = report["depth_disagreement_mm"]
    assert 0 < dd["calibration"] < dd["ground_truth"]


# --------------------------------------------------------------------------------------------
# --stream: the incremental engine over a scene's frames


def test_stream_writes_batch_stats_and_records(tmp_path: Path) -> None:
    scene = make_rig(SyntheticOptions(kind="bar", n_frames=3, seed=7))
    root = tmp_path / "scene"
    write_scene(scene, root)
    out = tmp_path / "cal.json"
    records = tmp_path / "records"
    assert main(["calibrate", str(root), "--stream", "--records", str(records), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == CALIBRATION_FORMAT
    stats = doc["stats"]
    assert stats["batches"] == 3 and stats["version"] == 3
    assert len(stats["batch_seconds"]) == 3 and all(s > 0 for s in stats["batch_seconds"])
    assert stats["events"] == []
    assert sorted(p.name for p in records.iterdir()) == [f"batch-{k:06d}.npz" for k in range(3)]
    assert scene.ground_truth is not None
    est = {c: np.array(v["T_ref_cam"]) for c, v in doc["cameras"].items()}
    errs = pose_errors(scene.ground_truth, est, scene.reference)
    assert max(errs.rot_deg.values()) <= 0.1 and max(errs.trans_mm.values()) <= 5.0
    assert all(v["sigma_trans_m"] > 0 for c, v in doc["cameras"].items() if c != scene.reference)


def test_records_need_stream(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    assert main(["calibrate", str(root), "--records", str(tmp_path / "r")]) == 2
    assert "--records: only with --stream" in capsys.readouterr().err


def test_jackknife_only_for_a_batch_solve(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    assert main(["calibrate", str(root), "--stream", "--jackknife"]) == 2
    assert "--jackknife: only for the batch solve" in capsys.readouterr().err


def test_jackknife_sigmas_cover_the_re_solves_spread(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--jackknife`` solves the scene again without each non-reference camera: every camera's
    sigma is at least that spread (reported beside it) and at least the plain solve's, its pose
    the plain solve's."""
    scene = make_rig(SyntheticOptions(width=160, height=120, fx=130.0, n_cameras=4, n_frames=1, seed=2))
    root = tmp_path / "scene"
    write_scene(scene, root)
    out_plain, out_jk = tmp_path / "plain.json", tmp_path / "jk.json"
    assert main(["calibrate", str(root), "--prior", "scene", "--out", str(out_plain)]) in (0, 3)
    assert main(["calibrate", str(root), "--prior", "scene", "--jackknife", "--out", str(out_jk)]) in (0, 3)
    plain, jk = json.loads(out_plain.read_text()), json.loads(out_jk.read_text())
    # a rig the images find registered: the default publishes the model's covariance, no re-solves
    assert not any(e.get("evidence", {}).get("confounded") for e in plain["stats"]["camera_status"].values())
    assert "jackknife" not in plain["stats"].get("uncertainty", {})
    assert jk["stats"]["uncertainty"]["jackknife_why"] == "asked"
    spread = jk["stats"]["uncertainty"]["jackknife"]
    others = [c for c in scene.camera_ids if c != scene.reference]
    assert sorted(spread) == sorted(others)  # 3 deletions each leave 2 samples per camera
    moved = False
    for c in others:
        cam, base = jk["cameras"][c], plain["cameras"][c]
        np.testing.assert_allclose(cam["T_ref_cam"], base["T_ref_cam"], atol=1e-9)
        assert cam["sigma_rot_deg"] >= spread[c]["rot_deg"] * (1 - 1e-9)
        assert 1000.0 * cam["sigma_trans_m"] >= spread[c]["trans_mm"] * (1 - 1e-9)
        assert cam["sigma_rot_deg"] >= base["sigma_rot_deg"] * (1 - 1e-9)
        assert cam["sigma_trans_m"] >= base["sigma_trans_m"] * (1 - 1e-9)
        assert spread[c]["sigma_trans_mm_before"] == pytest.approx(1000.0 * base["sigma_trans_m"])
        moved |= spread[c]["trans_mm"] > 0.0
    assert moved  # the re-solves do move the cameras: the spread is measured, not zero


def test_a_weak_camera_is_reported_with_its_reason(capsys: pytest.CaptureFixture[str]) -> None:
    """The stderr line of a ``weak`` camera carries the status's reason (why: the data's sigma, the
    published sigma or images misregistered rig-wide), its weakest direction and what would help;
    a weak camera alone exits 0, an inconsistent one 3."""
    from gmac_graph.cli import _report_status

    weak = {
        "status": "weak",
        "reason": "its published uncertainty: 2 sigma of its translation is 0.024 m, beyond 0.02 m",
        "help": "more overlap",
        "weakest": {"kind": "translation", "axis": [1.0, 0.0, 0.0], "sigma": 0.012},
    }
    assert _report_status({"camera_status": {"c0": {"status": "reference"}, "c1": weak}}) == 0
    err = capsys.readouterr().err
    assert "gmac: camera c1: weak: its published uncertainty: 2 sigma" in err, err
    assert "weakest: translation about/along [+1.00, +0.00, +0.00]" in err
    assert "would help: more overlap" in err
    bad = {"status": "inconsistent", "reason": "its images are misregistered"}
    assert _report_status({"camera_status": {"c1": weak, "c2": bad}}) == 3
    assert "gmac: camera c2: inconsistent: its images are misregistered" in capsys.readouterr().err


def test_records_must_be_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_valid(tmp_path)
    (tmp_path / "file").write_text("x")
    assert main(["calibrate", str(root), "--stream", "--records", str(tmp_path / "file")]) == 2
    assert "--records" in capsys.readouterr().err


@needs_seg_a
def test_e2e_features_prior_without_priors_or_ground_truth(tmp_path: Path) -> None:
    """The default prior on a scene stripped of its priors and ground truth: the refined poses
    agree with the depth and carry the images better than the ground truth does, and lie within
    30 mm of it (the motion capture is itself about 1 cm off, and not the depth optimum)."""
    copy = tmp_path / "seg_a_bare"
    shutil.copytree(SEG_A, copy)
    edit_json(copy / "scene.json", lambda d: (d.pop("ground_truth"), d.pop("priors")))
    out = tmp_path / "cal.json"
    assert main(["calibrate", str(copy), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["prior_source"] == "features"
    prior = doc["stats"]["prior"]
    assert prior["unplaced"] == [] and len(prior["edges"]) >= 5
    scene = load_scene(SEG_A)
    assert scene.ground_truth is not None
    est = {c: np.array(v["T_ref_cam"]) for c, v in doc["cameras"].items()}
    errs = pose_errors(scene.ground_truth, est, scene.reference)
    assert max(errs.trans_mm.values()) <= 30.0, errs.trans_mm
    batch = batch_from_scene(scene, SolveOptions())
    ids = scene.camera_ids
    dd_gt = depth_disagreement(batch.K, batch.depths, [scene.ground_truth[c] for c in ids])
    dd_est = depth_disagreement(batch.K, batch.depths, [est[c] for c in ids])
    assert dd_est < dd_gt
    ncc_gt = image_agreement(batch.K, batch.depths, batch.images, [scene.ground_truth[c] for c in ids])
    assert image_agreement(batch.K, batch.depths, batch.images, [est[c] for c in ids]) > ncc_gt


@pytest.mark.parametrize(
    ("argv", "field", "gain"),
    [([], False, True), (["--depth-field"], True, True), (["--depth-field", "--no-depth-gain"], True, False)],
)
def test_depth_field_flag(tmp_path: Path, argv: list[str], field: bool, gain: bool) -> None:
    """``--depth-field`` turns the depth-scale field on (off by default); ``--no-depth-gain`` still
    holds the gains beside it (the solve then estimates no field: it needs ``depth_gain``)."""
    from gmac_graph.cli import _options, build_parser

    opt = _options(build_parser().parse_args(["calibrate", str(tmp_path), *argv]))
    assert opt.depth_field is field and opt.depth_gain is gain
