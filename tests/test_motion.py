"""Moving rigs (issue 22): the generator's static room and rig path, and calibration from motion."""

from __future__ import annotations

import json
import math
from functools import cache

import numpy as np
import pytest

from gmac_graph.geometry import FloatArray, invert, rotation_error_deg
from gmac_graph.io.scene import SceneError, load_scene, write_scene
from gmac_graph.synthetic.generator import depth_noise_sigma
from gmac_graph.synthetic.motion import MotionOptions, MovingRig, make_moving_rig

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


def test_moving_scene_round_trip(tmp_path: object) -> None:
    from pathlib import Path

    root = Path(str(tmp_path))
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
