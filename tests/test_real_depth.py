"""The batch solve on each kind of real-sensor artefact (gmac_graph.synthetic.artefacts), one at a time, and
loud failure: a camera the data cannot reach is reported unconstrained and `gmac calibrate`
exits 3 naming it; scattered invalid depth no longer leaves the prior unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from gmac_graph.cli import main
from gmac_graph.geometry import rotation_error_deg, translation_error_mm
from gmac_graph.io.scene import write_scene
from gmac_graph.rig import batch_from_scene
from gmac_graph.solve.batch import solve_batch
from gmac_graph.synthetic.artefacts import ARTEFACTS
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig


def worst(scene, T):
    gt = scene.ground_truth
    rot = max(rotation_error_deg(gt[c], T[i]) for i, c in enumerate(scene.camera_ids))
    trans = max(translation_error_mm(gt[c], T[i]) for i, c in enumerate(scene.camera_ids))
    return rot, trans


@pytest.mark.parametrize("artefact", [a for a in ARTEFACTS if a != "correlated"])
def test_each_artefact_kind_is_calibrated_from_network_level_priors(artefact):
    scene = make_rig(SyntheticOptions(kind="inward", seed=3, artefacts=(artefact,)))
    T0 = [scene.priors[c] for c in scene.camera_ids]
    res = solve_batch(batch_from_scene(scene), T0)
    rot, trans = worst(scene, res.T_ref_cam)
    assert rot <= 0.1 and trans <= 4.0, (artefact, rot, trans)
    assert res.stats["failures"] == [] and res.stats["unconstrained"] == []
    assert all(s["status"] in ("ok", "reference") for s in res.stats["camera_status"].values())


def test_correlated_depth_error_is_reported_as_measured():
    """Per-camera fixed-pattern depth error (0.3 % of the range) is systematic: no solve removes it;
    the solve still moves far from its start, and the worst camera stays within 0.5 deg / 20 mm."""
    scene = make_rig(SyntheticOptions(kind="inward", seed=3, artefacts=("correlated",)))
    T0 = [scene.priors[c] for c in scene.camera_ids]
    res = solve_batch(batch_from_scene(scene), T0)
    rot, trans = worst(scene, res.T_ref_cam)
    assert rot <= 0.5 and trans <= 20.0
    assert worst(scene, T0)[1] > 2 * trans


def test_speckled_depth_is_not_a_silent_no_op():
    """5 % scattered invalid pixels: the points still associate (validity is decided at
    association on mask-tolerant planes) and the solve lands near the truth, not on its prior."""
    scene = make_rig(SyntheticOptions(kind="inward", seed=5, artefacts=("speckle",), speckle_fraction=0.05))
    T0 = [scene.priors[c] for c in scene.camera_ids]
    res = solve_batch(batch_from_scene(scene), T0)
    assert res.stats["factors"]["points"] > 1000
    rot, trans = worst(scene, res.T_ref_cam)
    assert rot <= 0.1 and trans <= 4.0


def test_a_camera_the_data_cannot_reach_is_unconstrained_and_exits_3(tmp_path, capsys):
    scene = make_rig(
        SyntheticOptions(kind="bar", n_cameras=3, n_frames=1, seed=2, width=160, height=120, fx=130)
    )
    for frame in scene.frames:  # camera c2 sees nothing: no depth, a blank image
        frame.depths["c2"] = np.zeros_like(frame.depths["c2"])
        frame.images["c2"] = np.zeros_like(frame.images["c2"])
    res = solve_batch(batch_from_scene(scene), [scene.priors[c] for c in scene.camera_ids])
    assert res.stats["camera_status"]["c2"]["status"] == "unconstrained"
    assert res.stats["camera_status"]["c1"]["status"] in ("ok", "weak")
    write_scene(scene, tmp_path / "scene")
    code = main(["calibrate", str(tmp_path / "scene"), "--prior", "scene", "--out", str(tmp_path / "c.json")])
    assert code == 3
    err = capsys.readouterr().err
    assert "camera c2: unconstrained" in err
    assert (tmp_path / "c.json").exists()  # the calibration is still written, with its statuses
