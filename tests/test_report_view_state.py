"""The live page's data (service.api.pages.rig_state) from a calibration, without a browser: where each
camera's frustum and ellipsoid are, what the page is told about status, and the change stamp."""

from __future__ import annotations

import numpy as np
import pytest

from gmac_graph.synthetic.generator import SyntheticOptions, make_rig
from service.api.pages import rig_state, stamp
from tests.test_report_export import STATUS, make_calibration


def rig_of(scene: object) -> dict[str, object]:
    cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]  # type: ignore[attr-defined]
    return {"id": "r1", "name": "test", "reference": "c0", "cameras": cams, "batches": 3, "applied": 2}


def test_state_places_each_camera_where_the_calibration_puts_it() -> None:
    scene = make_rig(SyntheticOptions(width=160, height=120, fx=130.0, n_cameras=3, n_frames=1, seed=1))
    assert scene.ground_truth is not None
    calib = make_calibration(scene)
    calib.stats["camera_status"] = STATUS
    state = rig_state(rig_of(scene), calib.to_json(), [{"type": "camera_moved", "camera": "c2", "batch": 2}])
    assert state["rig"]["queued"] == 1 and state["events"] == [
        {"type": "camera_moved", "camera": "c2", "batch": 2}
    ]
    assert [c["id"] for c in state["cameras"]] == scene.camera_ids
    gain = state["exaggeration"]
    assert gain > 1  # 2-4 mm ellipsoids on a rig metres wide are drawn larger, and the page says by how much
    for cam in state["cameras"]:
        T = scene.ground_truth[cam["id"]]
        F = np.array(cam["frustum"])
        np.testing.assert_allclose(F[0], T[:3, 3], atol=1e-9)  # the apex is the camera centre
        # the image corners lie along the camera's viewing direction, at the frustum's depth
        depth = (F[1:] - F[0]) @ T[:3, 2]
        np.testing.assert_allclose(depth, state["size"], rtol=1e-9)
    # c2's sigma is twice c1's: its ellipsoid's semi-axes are twice as long; none on the reference
    semi = {c["id"]: np.linalg.norm(np.array(c["ellipsoid"]), axis=1) for c in state["cameras"]}
    np.testing.assert_allclose(semi["c1"], [2 * 0.002 * gain] * 3, rtol=1e-6)
    np.testing.assert_allclose(semi["c2"], 2 * semi["c1"], rtol=1e-6)
    np.testing.assert_allclose(semi["c0"], 0, atol=1e-9)
    by_id = {c["id"]: c for c in state["cameras"]}
    assert by_id["c1"]["status"]["status"] == "weak" and by_id["c1"]["status"]["sigma"] == pytest.approx(4.0)
    assert by_id["c0"]["sigma_trans_mm"] == 0.0


def test_state_before_any_calibration_and_the_stamp() -> None:
    scene = make_rig(SyntheticOptions(width=160, height=120, fx=130.0, n_cameras=3, n_frames=1, seed=1))
    state = rig_state(rig_of(scene), None, [])
    assert [c for c in state["cameras"]] == [{"id": c} for c in scene.camera_ids]  # no pose yet
    rig = {"version": 1, "batches": 2, "applied": 1, "failed": 0}
    assert stamp(rig, 0) != stamp({**rig, "applied": 2}, 0) != stamp({**rig, "applied": 2}, 1)
    assert stamp(rig, 0) == stamp(dict(rig), 0)
