"""The network priors (VGGT, MapAnything): their pure-numpy pieces (pose encodings, checkpoint
pruning, preprocessing geometry, output conversion) and their lazy-import errors, without torch.
The full adapters run only where the package, torch and a local checkpoint are there."""

from __future__ import annotations

import math
import os
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from gmac_graph.geometry import invert, rotation_error_deg, so3_exp
from gmac_graph.priors import mapanything as ma
from gmac_graph.priors import vggt as vg
from gmac_graph.priors.base import PriorError
from gmac_graph.rig import rig_batch


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return so3_exp(a / np.linalg.norm(a) * math.radians(deg))


def random_pose(rng: np.random.Generator, t_scale: float = 1.0) -> np.ndarray:
    return pose(so3_exp(rng.normal(size=3)), rng.normal(size=3) * t_scale)


def vggt_reference_quat_to_mat(q: np.ndarray) -> np.ndarray:
    """VGGT's own ``quat_to_mat`` (PyTorch3D's, real part last), transcribed to numpy."""
    i, j, k, r = q
    two_s = 2.0 / float(q @ q)
    return np.array(
        [
            [1 - two_s * (j * j + k * k), two_s * (i * j - k * r), two_s * (i * k + j * r)],
            [two_s * (i * j + k * r), 1 - two_s * (i * i + k * k), two_s * (j * k - i * r)],
            [two_s * (i * k - j * r), two_s * (j * k + i * r), 1 - two_s * (i * i + j * j)],
        ]
    )


K640 = np.array([[525.0, 0.0, 319.5], [0.0, 530.0, 239.5], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# pose encoding


def test_decode_identity():
    T, fov_h, fov_w = vg.decode_pose_encoding(np.array([[0, 0, 0, 0, 0, 0, 1, 1.0, 1.2]]))
    assert np.allclose(T[0], np.eye(4))
    assert fov_h.tolist() == [1.0] and fov_w.tolist() == [1.2]


def test_decode_known_rotations():
    s, c = math.sin(math.radians(45)), math.cos(math.radians(45))
    enc = np.array(
        [
            [1.0, 2.0, 3.0, 0.0, 0.0, s, c, 0.9, 1.1],  # 90 deg about z
            [-1.0, 0.5, 2.0, math.sin(math.radians(15)), 0.0, 0.0, math.cos(math.radians(15)), 0.9, 1.1],
        ]
    )
    T, _, _ = vg.decode_pose_encoding(enc)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.allclose(T[0], pose(Rz, [1.0, 2.0, 3.0]), atol=1e-12)
    c30, s30 = math.cos(math.radians(30)), math.sin(math.radians(30))
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, c30, -s30], [0.0, s30, c30]])
    assert np.allclose(T[1], pose(Rx, [-1.0, 0.5, 2.0]), atol=1e-12)
    # the rotation maps world points into the camera: x_cam = R x_world + t
    assert np.allclose(T[0][:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])


def test_quaternion_order_is_xyzw():
    half = math.radians(15)
    intended = rot([1, 0, 0], 30)
    xyzw = np.array([0, 0, 0, math.sin(half), 0, 0, math.cos(half), 1, 1])
    wxyz = np.array([0, 0, 0, math.cos(half), math.sin(half), 0, 0, 1, 1])
    T_ok, _, _ = vg.decode_pose_encoding(xyzw[None])
    T_bad, _, _ = vg.decode_pose_encoding(wxyz[None])
    assert rotation_error_deg(pose(intended, [0, 0, 0]), T_ok[0]) < 1e-9
    assert rotation_error_deg(pose(intended, [0, 0, 0]), T_bad[0]) > 90.0


def test_quaternion_matches_vggt_formula_and_normalizes():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4) * rng.uniform(0.2, 5.0)  # unnormalized on purpose
        R = vg.quat_to_rotation(q)
        assert np.allclose(R, vggt_reference_quat_to_mat(q), atol=1e-12)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R, vg.quat_to_rotation(q / np.linalg.norm(q)), atol=1e-12)
    enc = np.array([[0.1, 0.2, 0.3, 0.0, 0.0, 3.0 * math.sin(0.3), 3.0 * math.cos(0.3), 1, 1]])
    T, _, _ = vg.decode_pose_encoding(enc)
    assert np.allclose(T[0][:3, :3], rot([0, 0, 1], math.degrees(0.6)), atol=1e-12)
    with pytest.raises(ValueError, match="quaternion"):
        vg.quat_to_rotation(np.zeros(4))


def test_encode_decode_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = random_pose(rng, 2.0)
        fh, fw = rng.uniform(0.3, 2.0, size=2)
        enc = vg.encode_pose(T, fh, fw)
        assert enc.shape == (9,) and enc[6] >= 0
        assert np.isclose(np.linalg.norm(enc[3:7]), 1.0)
        T2, fh2, fw2 = vg.decode_pose_encoding(enc[None])
        assert np.allclose(T2[0], T, atol=1e-10)
        assert np.isclose(fh2[0], fh) and np.isclose(fw2[0], fw)
        assert np.allclose(vg.encode_pose(T2[0], fh2[0], fw2[0]), enc, atol=1e-10)
    # near-180-degree rotations take the other branches of the matrix -> quaternion conversion
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]):
        T = pose(rot(axis, 179.9), [0, 0, 0])
        T2, _, _ = vg.decode_pose_encoding(vg.encode_pose(T, 1, 1)[None])
        assert np.allclose(T2[0], T, atol=1e-10)


def encodings_from_truth(T_ref_cam: list[np.ndarray], order: list[int], world_scale: float, seed: int = 1):
    """VGGT-like encodings of cameras in input ``order``: the world is the first input camera,
    distances divided by ``world_scale`` (VGGT's normalization)."""
    rng = np.random.default_rng(seed)
    T_first_ref = invert(T_ref_cam[order[0]])
    rows = []
    for c in order:
        T_first_cam = T_first_ref @ T_ref_cam[c]
        T_first_cam[:3, 3] /= world_scale
        rows.append(vg.encode_pose(invert(T_first_cam), *rng.uniform(0.8, 1.2, size=2)))
    return np.array(rows)


def test_poses_from_encoding_with_reference_not_first():
    rng = np.random.default_rng(5)
    truth = [np.eye(4)] + [random_pose(rng, 0.5) for _ in range(3)]  # T_ref_cam, camera 0 = reference
    order = [2, 0, 3, 1]  # the reference is the second input image
    # arbitrary world: T_cam_world = inv(T_world_ref @ T_ref_cam)
    T_world_ref = random_pose(rng, 3.0)
    enc = np.array([vg.encode_pose(invert(T_world_ref @ truth[c]), 1.0, 1.0) for c in order])
    T_in = vg.poses_from_encoding(enc, reference_index_in_input=1)
    assert np.allclose(T_in[1], np.eye(4))
    for i, c in enumerate(order):
        assert np.allclose(T_in[i], truth[c], atol=1e-9)
    # relative poses survive VGGT's scale normalization up to that scale
    enc = encodings_from_truth(truth, order, world_scale=4.0)
    T_in = vg.poses_from_encoding(enc, 1)
    for i, c in enumerate(order):
        assert np.allclose(T_in[i][:3, :3], truth[c][:3, :3], atol=1e-9)
        assert np.allclose(T_in[i][:3, 3] * 4.0, truth[c][:3, 3], atol=1e-9)
    with pytest.raises(ValueError, match="reference_index_in_input"):
        vg.poses_from_encoding(enc, 4)


# --------------------------------------------------------------------------------------------
# checkpoints


class FakeTensor:
    def __init__(self, n: int) -> None:
        self.n = n

    def numel(self) -> int:
        return self.n


def fake_vggt_state_dict() -> dict:
    return {
        "aggregator.patch_embed.weight": np.zeros((10, 10)),
        "aggregator.frame_blocks.0.attn.qkv.weight": np.zeros(5),
        "camera_head.trunk.0.weight": np.zeros((3, 4)),
        "depth_head.head.weight": FakeTensor(7),
        "point_head.head.weight": np.zeros(20),
        "track_head.fnet.weight": np.zeros((3, 10)),
    }


def test_prune_state_dict():
    sd = fake_vggt_state_dict()
    pruned, kept, total = vg.prune_state_dict(sd, keep_depth=False)
    assert set(pruned) == {
        "aggregator.patch_embed.weight",
        "aggregator.frame_blocks.0.attn.qkv.weight",
        "camera_head.trunk.0.weight",
    }
    assert (kept, total) == (117, 174)
    pruned, kept, total = vg.prune_state_dict(sd, keep_depth=True)
    assert "depth_head.head.weight" in pruned and (kept, total) == (124, 174)
    assert pruned["depth_head.head.weight"] is sd["depth_head.head.weight"]  # no copies


def test_prune_state_dict_module_prefix_and_wrappers():
    sd = {f"module.{k}": v for k, v in fake_vggt_state_dict().items()}
    sd["module.module.camera_head.extra"] = np.zeros(2)
    pruned, kept, total = vg.prune_state_dict(sd, keep_depth=False)
    assert all(not k.startswith("module.") for k in pruned)
    assert "camera_head.extra" in pruned and (kept, total) == (119, 176)
    inner = fake_vggt_state_dict()
    assert vg.unwrap_checkpoint({"model": inner}) is inner
    assert vg.unwrap_checkpoint({"state_dict": inner, "epoch": 3}) is inner
    assert vg.unwrap_checkpoint(inner) is inner
    with pytest.raises(PriorError, match=r"ckpt\.pt: expected a state dict"):
        vg.unwrap_checkpoint([1, 2], "ckpt.pt")


def test_prune_state_dict_rejects_other_checkpoints():
    with pytest.raises(PriorError, match=r"model\.pt: not a VGGT checkpoint.*camera_head"):
        vg.prune_state_dict({"aggregator.w": np.zeros(2), "encoder.w": np.zeros(2)}, False, "model.pt")
    with pytest.raises(PriorError, match=r"not a VGGT checkpoint.*aggregator"):
        vg.prune_state_dict({"backbone.w": np.zeros(2)}, False)
    sd = fake_vggt_state_dict()
    del sd["depth_head.head.weight"]
    vg.prune_state_dict(sd, keep_depth=False)
    with pytest.raises(PriorError, match="depth_head"):
        vg.prune_state_dict(sd, keep_depth=True)


# --------------------------------------------------------------------------------------------
# preprocessing geometry


def test_geometry_crop_landscape():
    g = vg.preprocess_geometry(640, 480, K640, "crop")
    assert (g.width, g.height) == (518, 392)  # 480 * 518 / 640 = 388.5 -> round(27.75) * 14
    sx, sy = 518 / 640, 392 / 480
    assert g.scale == (sx, sy) and sx != sy and g.offset == (0, 0)
    expected = np.array(
        [[525.0 * sx, 0.0, (319.5 + 0.5) * sx - 0.5], [0.0, 530.0 * sy, (239.5 + 0.5) * sy - 0.5], [0, 0, 1]]
    )
    assert np.allclose(g.K, expected, rtol=0, atol=1e-12)
    # the image centre stays the image centre
    assert np.isclose(g.K[0, 2], (518 - 1) / 2) and np.isclose(g.K[1, 2], (392 - 1) / 2)


def test_geometry_crop_portrait():
    K = np.array([[500.0, 0.0, 239.5], [0.0, 500.0, 319.5], [0.0, 0.0, 1.0]])
    g = vg.preprocess_geometry(480, 640, K, "crop")
    rh = round(640 * 518 / 480 / 14) * 14
    assert rh == 686
    assert (g.width, g.height) == (518, 518) and g.offset == (0, -84)
    assert np.isclose(g.K[1, 1], 500.0 * 686 / 640)
    assert np.isclose(g.K[1, 2], (319.5 + 0.5) * 686 / 640 - 0.5 - 84)
    assert np.isclose(g.K[0, 2], (239.5 + 0.5) * 518 / 480 - 0.5)


def test_geometry_pad():
    g = vg.preprocess_geometry(640, 480, K640, "pad")
    assert (g.width, g.height) == (518, 518) and g.offset == (0, 63)
    assert np.isclose(g.K[1, 2], (239.5 + 0.5) * 392 / 480 - 0.5 + 63)
    assert np.isclose(g.K[0, 2], (319.5 + 0.5) * 518 / 640 - 0.5)
    gp = vg.preprocess_geometry(480, 640, K640, "pad")
    assert (gp.width, gp.height) == (518, 518) and gp.offset == (63, 0)  # 392 wide, centred
    assert np.isclose(gp.K[0, 2], (319.5 + 0.5) * 392 / 480 - 0.5 + 63)
    with pytest.raises(ValueError, match="mode"):
        vg.preprocess_geometry(640, 480, K640, "squash")


def test_pad_geometry_and_unmap():
    g = vg.preprocess_geometry(640, 480, K640, "crop")
    p = vg.pad_geometry(g, 518, 518)
    assert p.offset == (0, 63) and np.isclose(p.K[1, 2], g.K[1, 2] + 63)
    assert np.allclose(vg.unmap_intrinsics(p.K, p), K640, atol=1e-12)
    uv = np.array([[0.0, 0.0], [639.0, 479.0], [100.25, 300.75]])
    assert np.allclose(vg.from_network_pixels(p, vg.to_network_pixels(p, uv)), uv)


def blob_image(w: int, h: int, u: float, v: float, sigma: float = 2.5) -> NDArray[np.uint8]:
    """A black BGR image with a red Gaussian dot centred at pixel (u, v)."""
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    g = np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 2] = np.round(255 * g).astype(np.uint8)  # red in BGR
    return img


def centroid(channel: np.ndarray, radius: int = 8) -> np.ndarray:
    v0, u0 = np.unravel_index(int(np.argmax(channel)), channel.shape)
    win = channel[max(v0 - radius, 0) : v0 + radius + 1, max(u0 - radius, 0) : u0 + radius + 1]
    win = np.clip(win - 0.05, 0, None)
    y, x = np.mgrid[max(v0 - radius, 0) : v0 + radius + 1, max(u0 - radius, 0) : u0 + radius + 1]
    return np.array([(x * win).sum() / win.sum(), (y * win).sum() / win.sum()])


@pytest.mark.parametrize(
    ("w", "h", "mode"), [(640, 480, "crop"), (480, 640, "crop"), (640, 480, "pad"), (480, 640, "pad")]
)
def test_dot_lands_where_k_new_predicts(w, h, mode):
    K = np.array([[500.0, 0.0, (w - 1) / 2 + 7.0], [0.0, 505.0, (h - 1) / 2 - 5.0], [0.0, 0.0, 1.0]])
    X = np.array([0.21, -0.13, 1.7])  # a 3D point in the camera
    uv = (K @ X)[:2] / X[2]
    img = blob_image(w, h, *uv)
    g = vg.preprocess_geometry(w, h, K, mode)
    net = vg.preprocess_image(img, mode)
    assert net.dtype == np.float32 and net.shape == (3, g.height, g.width)
    assert net.min() >= 0.0 and net.max() <= 1.0
    expected = (g.K @ X)[:2] / X[2]
    u, v = np.round(expected).astype(int)
    assert net[0, v, u] > 0.9 and net[1, v, u] < 0.05 and net[2, v, u] < 0.05  # BGR -> RGB: red first
    redness = net[0] - net[1]  # 0 on the white padding
    assert np.linalg.norm(centroid(redness) - expected) < 1.0
    assert np.allclose(vg.to_network_pixels(g, uv[None])[0], expected)
    if mode == "pad":  # white padding: rows on top of a landscape image, columns left of a portrait
        assert np.all(net[:, :10] == 1.0) if w > h else np.all(net[:, :, :10] == 1.0)


def test_resample_round_trip_and_crop_hole():
    h, w = 640, 480  # portrait: crop mode drops rows
    K = np.array([[500.0, 0.0, 239.5], [0.0, 500.0, 319.5], [0.0, 0.0, 1.0]])
    g = vg.preprocess_geometry(w, h, K, "crop")
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    depth = 1.5 + 0.001 * x + 0.0005 * y
    net = vg.warp_to_network(depth.astype(np.float32), g)
    assert net.shape == (g.height, g.width)
    back = vg.resample_to_camera(net, g, w, h)
    seen = back > 0
    assert not seen[:60].any() and not seen[-60:].any()  # the cropped rows were not seen
    assert seen[100:-100].all()
    assert np.abs(back[100:-100, 5:-5] - depth[100:-100, 5:-5]).max() < 0.01
    assert np.isclose(vg.depth_scale([depth], [back / 2.5])[0], 2.5)
    assert np.isnan(vg.depth_scale([np.zeros((3, 3))], [np.ones((3, 3))])[0])


# --------------------------------------------------------------------------------------------
# VGGT outputs -> estimate (no torch)


def small_rig(with_depth: list[bool], reference: int, size=(64, 48), z: float = 2.0):
    """Three cameras with known T_ref_cam, small images and a fronto-parallel wall at depth z."""
    rng = np.random.default_rng(9)
    w, h = size
    K = np.array([[60.0, 0.0, (w - 1) / 2], [0.0, 60.0, (h - 1) / 2], [0.0, 0.0, 1.0]])
    truth = [random_pose(rng, 0.3) for _ in with_depth]
    truth = [invert(truth[reference]) @ T for T in truth]
    imgs: list[NDArray[np.uint8] | None] = [
        blob_image(w, h, w / 2 + 3 * i, h / 2) for i in range(len(with_depth))
    ]
    depths = [np.full((h, w), z) if d else None for d in with_depth]
    batch = rig_batch(
        [f"c{i}" for i in range(len(with_depth))], [K] * len(with_depth), reference, depths, imgs
    )
    return batch, truth


def fake_vggt_outputs(batch, truth, order, world_scale: float, z: float = 2.0):
    enc = encodings_from_truth(truth, order, world_scale)
    imgs = [batch.images[c][0] for c in range(len(truth))]
    geoms = vg.network_geometries(batch, imgs)
    depth = np.stack(
        [vg.warp_to_network(np.full(imgs[c].shape[:2], z / world_scale, np.float32), geoms[c]) for c in order]
    )
    return enc, depth, geoms


def test_estimate_from_vggt_outputs_sets_scale_from_depth():
    batch, truth = small_rig([True, False, True], reference=1)
    order = [1, 0, 2]
    enc, depth, geoms = fake_vggt_outputs(batch, truth, order, world_scale=3.0)
    est = vg.estimate_from_outputs(batch, order, geoms, enc, depth)
    assert est.metric and np.isclose(est.stats["metric_scale"], 3.0)
    for c in range(3):
        assert np.allclose(est.T_ref_cam[c], truth[c], atol=1e-9)
    assert est.sigma_rot_deg == [2.0, 0.0, 2.0]
    assert np.allclose(est.sigma_trans_m, [0.3, 0.0, 0.3])
    assert est.depth is not None and all(d is not None for d in est.depth)
    assert np.allclose(est.depth[1][5:-5, 5:-5], 2.0)
    # the network's intrinsics mapped back: the principal point near our image centre
    K0 = np.array(est.stats["network_intrinsics"]["c0"])
    assert abs(K0[0, 2] - 31.5) < 1.0 and abs(K0[1, 2] - 23.5) < 1.0


def test_estimate_from_vggt_outputs_non_metric_without_depth_head():
    batch, truth = small_rig([True, True, True], reference=0)
    order = [0, 1, 2]
    enc, _, geoms = fake_vggt_outputs(batch, truth, order, world_scale=3.0)
    est = vg.estimate_from_outputs(batch, order, geoms, enc, None)
    assert not est.metric and est.depth is None
    for c in range(3):
        assert np.allclose(est.T_ref_cam[c][:3, :3], truth[c][:3, :3], atol=1e-9)
        assert np.allclose(est.T_ref_cam[c][:3, 3] * 3.0, truth[c][:3, 3], atol=1e-9)
    with pytest.raises(ValueError, match="order"):
        vg.estimate_from_outputs(batch, [1, 0, 2], geoms, enc, None)


def test_vggt_prior_estimate_with_a_fake_network(tmp_path, monkeypatch):
    ckpt = tmp_path / "vggt.pt"
    ckpt.write_bytes(b"not read")
    batch, truth = small_rig([False, True, True], reference=2)
    order = [2, 0, 1]
    enc, depth, _ = fake_vggt_outputs(batch, truth, order, world_scale=0.5)
    prior = vg.VggtPrior(ckpt, "cpu")
    seen = {}

    def fake_load(keep_depth: bool = False):
        seen["keep_depth"] = keep_depth
        return "model"

    def fake_forward(model, images):
        seen["images"] = images
        return enc, depth

    monkeypatch.setattr(prior, "load", fake_load)
    monkeypatch.setattr(prior, "_forward", fake_forward)
    est = prior.estimate(batch)
    assert seen["keep_depth"] is True  # camera c0 has no depth
    assert seen["images"].shape == (3, 3, 392, 518)
    # the reference's image first: its dot is at x = w/2 + 3*2 in the camera
    first = centroid(seen["images"][0][0])
    assert (
        abs(first[0] - vg.to_network_pixels(vg.preprocess_geometry(64, 48, np.eye(3)), [[38.0, 24.0]])[0, 0])
        < 1
    )
    assert est.metric and np.isclose(est.stats["metric_scale"], 0.5)
    for c in range(3):
        assert np.allclose(est.T_ref_cam[c], truth[c], atol=1e-9)
    assert est.stats["prior"] == "vggt" and "forward_s" in est.stats


# --------------------------------------------------------------------------------------------
# lazy imports and errors


def test_vggt_missing_checkpoint(tmp_path):
    with pytest.raises(PriorError, match=r"--backbone-checkpoint: .*nothing\.pt: no such file"):
        vg.VggtPrior(tmp_path / "nothing.pt", "cpu")
    with pytest.raises(PriorError, match="--backbone-checkpoint"):
        ma.MapAnythingPrior(tmp_path / "nothing", "cpu")


def test_vggt_without_torch_names_the_install_step(tmp_path, monkeypatch):
    ckpt = tmp_path / "vggt.safetensors"
    ckpt.write_bytes(b"dummy")
    prior = vg.VggtPrior(ckpt, "cpu")
    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` fail, installed or not
    with pytest.raises(PriorError, match=r"pip install -e '\.\[network\]'"):
        prior.load()
    with pytest.raises(PriorError, match=r"pip install -e '\.\[network\]'"):
        ma.MapAnythingPrior(ckpt, "cpu").load()


def test_vggt_without_vggt_names_the_install_step(tmp_path, monkeypatch):
    ckpt = tmp_path / "vggt.pt"
    ckpt.write_bytes(b"dummy")
    prior = vg.VggtPrior(ckpt, "cpu")
    monkeypatch.setattr(vg, "import_torch", lambda device=None: types.SimpleNamespace())
    for name in ("vggt", "vggt.models", "vggt.models.vggt"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(PriorError, match=r"pip install git\+https://github.com/facebookresearch/vggt"):
        prior.load()


def test_cuda_without_cuda_names_device(monkeypatch):
    fake_torch = types.SimpleNamespace(cuda=types.SimpleNamespace(is_available=lambda: False))
    monkeypatch.setitem(sys.modules, "torch", fake_torch)
    with pytest.raises(PriorError, match="--device"):
        vg.import_torch("cuda")
    assert vg.import_torch("cpu") is fake_torch


def test_camera_without_image_is_named(tmp_path):
    ckpt = tmp_path / "vggt.pt"
    ckpt.write_bytes(b"dummy")
    batch, _ = small_rig([True, True, True], reference=0)
    batch.images[1] = None
    with pytest.raises(PriorError, match="camera c1 has no image"):
        vg.VggtPrior(ckpt, "cpu").estimate(batch)
    with pytest.raises(PriorError, match="camera c1 has no image"):
        ma.MapAnythingPrior(ckpt, "cpu").estimate(batch)


def test_bad_device_is_named(tmp_path):
    ckpt = tmp_path / "vggt.pt"
    ckpt.write_bytes(b"dummy")
    with pytest.raises(PriorError, match="--device"):
        vg.VggtPrior(ckpt, "tpu")


# --------------------------------------------------------------------------------------------
# MapAnything pure pieces


def test_mapanything_target_size_and_geometry():
    assert ma.target_size([(640, 480)]) == (518, 392)
    assert ma.target_size([(480, 640)]) == (392, 518)
    assert ma.target_size([(1920, 1080), (1280, 720)]) == (518, 294)
    g = ma.view_geometry(640, 480, K640, (518, 392))
    s = 392 / 480  # the larger of 518/640 and 392/480: the image covers the target
    assert g.scale == (523 / 640, 392 / 480) and g.offset == (-2, 0)
    assert (g.width, g.height) == (518, 392)
    assert np.isclose(g.K[0, 0], 525.0 * 523 / 640) and np.isclose(g.K[1, 1], 530.0 * s)
    assert np.isclose(g.K[0, 2], (319.5 + 0.5) * 523 / 640 - 0.5 - 2)
    assert np.isclose(g.K[1, 2], (239.5 + 0.5) * s - 0.5)


def test_mapanything_dot_lands_where_k_predicts():
    w, h = 640, 480
    X = np.array([-0.3, 0.2, 2.1])
    uv = (K640 @ X)[:2] / X[2]
    g = ma.view_geometry(w, h, K640, ma.target_size([(w, h)]))
    rgb = ma.resize_image(blob_image(w, h, *uv), g)
    assert rgb.dtype == np.uint8 and rgb.shape == (392, 518, 3)
    expected = (g.K @ X)[:2] / X[2]
    assert np.linalg.norm(centroid(rgb[..., 0].astype(float) / 255) - expected) < 1.0


def test_poses_from_cam2world():
    rng = np.random.default_rng(2)
    truth = [random_pose(rng, 0.4) for _ in range(4)]
    truth = [invert(truth[2]) @ T for T in truth]  # camera 2 is the reference
    T_world_ref = random_pose(rng, 5.0)
    T_world_cam = [T_world_ref @ T for T in truth]
    out = ma.poses_from_cam2world(T_world_cam, 2)
    assert np.allclose(out[2], np.eye(4))
    for a, b in zip(out, truth, strict=True):
        assert np.allclose(a, b, atol=1e-9)


def test_build_views_and_estimate_from_outputs():
    batch, truth = small_rig([True, False, True], reference=2)
    order = [2, 0, 1]
    views = ma.build_views(batch, order)
    assert [v.camera for v in views] == order
    assert views[0].image_rgb.shape == (392, 518, 3)
    assert views[2].depth is None and views[0].depth is not None
    assert np.allclose(views[0].depth[2:-2, 2:-2], 2.0)
    T_world_ref = random_pose(np.random.default_rng(4), 2.0)
    outputs = []
    for v in views:
        K_net = v.K.copy()
        outputs.append(
            {
                "camera_poses": T_world_ref @ truth[v.camera],
                "depth_z": np.full((v.geometry.height, v.geometry.width), 2.0),
                "intrinsics": K_net,
                "metric_scaling_factor": np.array([1.3]),
            }
        )
    est = ma.estimate_from_outputs(batch, views, outputs, 2.0, 0.1)
    assert est.metric
    for c in range(3):
        assert np.allclose(est.T_ref_cam[c], truth[c], atol=1e-9)
    assert est.sigma_rot_deg == [2.0, 2.0, 0.0] and est.sigma_trans_m == [0.1, 0.1, 0.0]
    assert est.depth is not None and np.allclose(est.depth[0][3:-3, 3:-3], 2.0)
    assert np.allclose(est.stats["network_intrinsics"]["c1"], batch.K[1], atol=1e-9)
    assert est.stats["depth_inputs"] == ["c2", "c0"] and est.stats["metric_scaling_factor"] == 1.3


def test_mapanything_prior_estimate_with_a_fake_network(tmp_path, monkeypatch):
    ckpt = tmp_path / "mapa"
    ckpt.mkdir()
    batch, truth = small_rig([True, True, False], reference=1)
    prior = ma.MapAnythingPrior(ckpt, "cpu")
    seen = {}

    def fake_run(model, views, device):
        seen["views"] = views
        return [{"camera_poses": truth[v.camera]} for v in views]

    monkeypatch.setattr(prior, "load", lambda: "model")
    monkeypatch.setattr(ma, "run_mapanything", fake_run)
    est = prior.estimate(batch)
    assert [v.camera for v in seen["views"]] == [1, 0, 2]
    assert [v.depth is not None for v in seen["views"]] == [True, True, False]
    for c in range(3):
        assert np.allclose(est.T_ref_cam[c], truth[c], atol=1e-9)
    assert est.metric and est.depth is None and est.stats["prior"] == "mapanything"


def test_mapanything_lazy_import_and_checkpoint_errors(tmp_path, monkeypatch):
    ckpt = tmp_path / "weights.pth"
    ckpt.write_bytes(b"dummy")
    monkeypatch.setattr(ma, "import_torch", lambda device=None: types.SimpleNamespace())
    for name in ("mapanything", "mapanything.models"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(
        PriorError, match=r"pip install git\+https://github.com/facebookresearch/map-anything"
    ):
        ma.MapAnythingPrior(ckpt, "cpu").load()
    # with the package there (stubbed), a file without a config.json beside it is named
    pkg = types.ModuleType("mapanything")
    models = types.ModuleType("mapanything.models")
    models.__dict__["MapAnything"] = object
    monkeypatch.setitem(sys.modules, "mapanything", pkg)
    monkeypatch.setitem(sys.modules, "mapanything.models", models)
    with pytest.raises(PriorError, match=r"weights\.pth: expected a MapAnything folder"):
        ma.MapAnythingPrior(ckpt, "cpu").load()


# --------------------------------------------------------------------------------------------
# the full adapters (only with the packages, torch and a local checkpoint)


def _synthetic_batch():
    from gmac_graph.options import SolveOptions
    from gmac_graph.rig import batch_from_scene
    from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

    scene = make_rig(SyntheticOptions(kind="inward", n_cameras=3, n_frames=1, seed=2))
    return scene, batch_from_scene(scene, SolveOptions())


def _device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def test_full_vggt_adapter_on_a_synthetic_rig():
    pytest.importorskip("torch", reason="torch is not installed (pip install -e '.[network]')")
    pytest.importorskip(
        "vggt", reason="vggt is not installed (pip install git+https://github.com/facebookresearch/vggt)"
    )
    ckpt = os.environ.get("GMAC_VGGT_CHECKPOINT")
    if not ckpt or not Path(ckpt).is_file():
        pytest.skip("GMAC_VGGT_CHECKPOINT does not point to a local VGGT checkpoint")
    scene, batch = _synthetic_batch()
    est = vg.VggtPrior(Path(ckpt), _device()).estimate(batch)
    assert scene.ground_truth is not None
    for cid, T in zip(scene.camera_ids, est.T_ref_cam, strict=True):
        assert rotation_error_deg(scene.ground_truth[cid], T) < 5.0, cid
    assert est.stats["params_kept"] < est.stats["params_total"]


def test_full_mapanything_adapter_on_a_synthetic_rig():
    pytest.importorskip("torch", reason="torch is not installed (pip install -e '.[network]')")
    pytest.importorskip(
        "mapanything",
        reason="mapanything is not installed (pip install git+https://github.com/facebookresearch/map-anything)",
    )
    ckpt = os.environ.get("GMAC_MAPANYTHING_CHECKPOINT")
    if not ckpt or not Path(ckpt).exists():
        pytest.skip("GMAC_MAPANYTHING_CHECKPOINT does not point to a local MapAnything checkpoint")
    scene, batch = _synthetic_batch()
    est = ma.MapAnythingPrior(Path(ckpt), _device()).estimate(batch)
    assert scene.ground_truth is not None and est.metric
    for cid, T in zip(scene.camera_ids, est.T_ref_cam, strict=True):
        assert rotation_error_deg(scene.ground_truth[cid], T) < 5.0, cid
