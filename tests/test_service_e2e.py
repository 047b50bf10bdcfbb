"""End to end through the real server (uvicorn on 127.0.0.1, SQLite WAL on disk, worker processes)
and the real SDK: a TUM segment to the core's bound, a synthetic stream, kill -9 mid-stream with
nothing acknowledged lost, the queue bound, reads while a solve runs, and the API key."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from gmac_client import Client, GmacError

from gmac_graph.geometry import rotation_error_deg, translation_error_mm
from gmac_graph.io.scene import Scene, load_scene, write_scene
from gmac_graph.measure.metrics import depth_disagreement, image_agreement
from gmac_graph.options import SolveOptions
from gmac_graph.rig import batch_from_scene
from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream, make_rig
from tests import data
from tests.servers import GMAC, Server

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")
SEG_A_NAME = "tum_fr3_cabinet/seg_a"


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    srv = Server(tmp_path / "data").start()
    yield srv
    srv.stop()


def cameras_of(scene: Scene) -> list[dict[str, Any]]:
    return [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]


def worst(gt: dict[str, np.ndarray], poses: dict[str, np.ndarray]) -> tuple[float, float]:
    return (
        max(rotation_error_deg(gt[c], poses[c]) for c in gt),
        max(translation_error_mm(gt[c], poses[c]) for c in gt),
    )


def rgb(bgr: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(bgr[:, :, ::-1])


def test_tum_segment_through_the_sdk(server: Server) -> None:
    seg_a = data.require(SEG_A_NAME)
    scene = load_scene(seg_a)
    with Client(server.url) as client:
        rig = client.create_rig(cameras=cameras_of(scene), reference=scene.reference, prior="scene")
        acks = client.submit_scene(rig.id, seg_a)
        assert len(acks) == len(scene.frames)
        cal = client.wait(rig.id, timeout=900)
    doc = cal.model_dump()
    assert doc["format"] == "gmac-calibration/1" and doc["version"] == 1 and doc["rig_id"] == rig.id
    assert doc["stats"]["batches"] == 1
    poses = {c: np.array(v["T_ref_cam"]) for c, v in doc["cameras"].items()}
    assert scene.ground_truth is not None
    # the motion capture is itself about 1 cm off (and not the depth or image optimum): the cues
    # that need no ground truth judge the result, the motion capture only bounds a gross failure
    _rot, trans = worst(scene.ground_truth, poses)
    assert trans <= 45.0
    batch = batch_from_scene(scene, SolveOptions())
    ids = scene.camera_ids
    ours = depth_disagreement(batch.K, batch.depths, [poses[c] for c in ids])
    truth = depth_disagreement(batch.K, batch.depths, [scene.ground_truth[c] for c in ids])
    assert ours < truth
    ncc_ours = image_agreement(batch.K, batch.depths, batch.images, [poses[c] for c in ids])
    ncc_truth = image_agreement(batch.K, batch.depths, batch.images, [scene.ground_truth[c] for c in ids])
    assert ncc_ours > ncc_truth


def test_synthetic_stream_through_the_sdk(server: Server) -> None:
    stream = SyntheticStream(SyntheticOptions(kind="bar", seed=21, n_frames=1))
    scene = stream.scene()
    n = 4
    try:
        with Client(server.url) as client:
            rig = client.create_rig(cameras=cameras_of(scene), reference=scene.reference, prior="features")
            acks = []
            for k in range(n):
                frame, gt = stream.batch(k)
                images = {c: rgb(frame.images[c]) for c in scene.camera_ids}
                depths = {c: frame.depths[c].astype(np.float32) for c in scene.camera_ids}
                acks.append(client.submit_frames(rig.id, images=images, depths=depths, t=float(k)))
            assert [a.index for a in acks] == list(range(n))
            cal = client.wait(rig.id, timeout=900)
            statuses = [client.batch(rig.id, a.batch_id) for a in acks]
            history = client.history(rig.id)
            events = client.events(rig.id)
    finally:
        stream.close()
    assert all(s.status == "applied" for s in statuses)
    assert [h.version for h in history] == list(range(1, n + 1))
    assert events == []
    doc = cal.model_dump()
    assert doc["version"] == n and doc["stats"]["batches"] == n
    rot, trans = worst(gt, {c: np.array(v["T_ref_cam"]) for c, v in doc["cameras"].items()})
    assert rot <= 0.1 and trans <= 5.0
    # the verdict per camera on this version (issue 18): the right cameras of a still rig are ok or weak
    status = doc["stats"]["camera_status"]
    assert set(status) == set(scene.camera_ids) and status[scene.reference]["status"] == "reference"
    assert all(s["status"] in ("ok", "weak") for c, s in status.items() if c != scene.reference), status
    # the uncertainty is published with every version and is not over-optimistic: the final
    # error of c3 lies within 4 sigma of it
    first, last = history[0].cameras["c3"].sigma_trans_m, history[-1].cameras["c3"].sigma_trans_m
    assert first is not None and last is not None and 0 < last < 3 * first
    assert translation_error_mm(gt["c3"], np.array(doc["cameras"]["c3"]["T_ref_cam"])) <= 4 * 1000 * last


LENS_90 = (-0.30, 0.12, 0.0006, -0.0004, -0.01)  # k1 -0.3 on a 90 deg lens (as tests/test_lens.py)


def test_lens_rig_through_the_sdk(server: Server, tmp_path: Path) -> None:
    """Issue 20 through the service: a rig whose lenses are declared (k1 -0.3, 90 deg) is calibrated
    within the issue's bound from frames rendered through those lenses, the rig keeps the lens, the
    live page's state names it; a lens that folds back is refused with 422 naming the camera."""
    scene = make_rig(
        SyntheticOptions(kind="bar", n_cameras=3, n_frames=1, fov_deg=90.0, dist=LENS_90, seed=100)
    )
    path = write_scene(scene, tmp_path / "lens-scene")
    cams = [{**c, "dist": list(LENS_90), "dist_model": "radtan"} for c in cameras_of(scene)]
    with Client(server.url) as client:
        folding = [dict(c) for c in cams]
        folding[1]["dist"] = [-0.3, 0.0, 0.0, 0.0, 0.0]  # turns back before the corner
        with pytest.raises(GmacError) as err:
            client.create_rig(cameras=folding, reference=scene.reference, prior="scene")
        assert err.value.status_code == 422 and "cameras[1]" in err.value.message, err.value.message
        assert client.rigs() == []  # the refused request left nothing behind
        rig = client.create_rig(cameras=cams, reference=scene.reference, prior="scene")
        assert [c.model_dump().get("dist") for c in client.rig(rig.id).cameras] == [list(LENS_90)] * 3
        client.submit_scene(rig.id, path)
        cal = client.wait(rig.id, timeout=900)
        state = httpx.get(f"{server.url}/rigs/{rig.id}/view/state", timeout=60.0).json()
    assert scene.ground_truth is not None
    poses = {c: np.array(v["T_ref_cam"]) for c, v in cal.model_dump()["cameras"].items()}
    rot, trans = worst(scene.ground_truth, poses)
    assert rot < 0.1 and trans < 4.0, (rot, trans)
    assert [c["lens"] for c in state["cameras"]] == ["radtan (5)"] * 3


def batches_of(scene: Scene) -> list[dict[str, Any]]:
    return [
        {
            "images": {c: rgb(f.images[c]) for c in scene.camera_ids},
            "depths": {c: f.depths[c].astype(np.float32) for c in scene.camera_ids},
            "t": float(k),
        }
        for k, f in enumerate(scene.frames)
    ]


def test_kill_9_mid_stream_loses_no_acknowledged_batch(tmp_path: Path) -> None:
    scene = make_rig(SyntheticOptions(kind="outward", seed=5, n_frames=6, width=320, height=240, fx=262.5))
    batches = batches_of(scene)
    data = tmp_path / "data"
    first = Server(data).start()
    acked = []
    try:
        with Client(first.url) as client:
            rig = client.create_rig(cameras=cameras_of(scene), reference=scene.reference)
            for b in batches[:4]:
                acked.append(client.submit_frames(rig.id, **b))
            pending = client.rig(rig.id)
        # kill -9 while acknowledged batches are still waiting (the first is still bootstrapping)
        first.kill()
        assert pending.applied < pending.batches == 4
    finally:
        first.stop()
    second = Server(data).start()
    try:
        with Client(second.url) as client:
            assert client.rig(rig.id).batches == 4
            for b in batches[4:]:
                acked.append(client.submit_frames(rig.id, **b))
            cal = client.wait(rig.id, timeout=900)
            statuses = [client.batch(rig.id, a.batch_id).status for a in acked]
    finally:
        second.stop()
    assert len({a.batch_id for a in acked}) == len(batches)
    assert statuses == ["applied"] * len(batches)
    doc = cal.model_dump()
    assert doc["stats"]["batches"] == len(batches) and doc["version"] == len(batches)
    assert scene.ground_truth is not None
    rot, trans = worst(scene.ground_truth, {c: np.array(v["T_ref_cam"]) for c, v in doc["cameras"].items()})
    assert rot <= 0.2 and trans <= 10.0  # half-resolution images: looser than the core's bound


def raw_batch(images: dict[str, np.ndarray]) -> tuple[dict[str, str], list[Any]]:
    files = [
        (f"image.{c}", (f"{c}.png", cv2.imencode(".png", im)[1].tobytes(), "image/png"))
        for c, im in images.items()
    ]
    return {"meta": json.dumps({"t": 0.0})}, files


def test_full_queue_answers_429_and_reads_go_on_while_solving(tmp_path: Path) -> None:
    scene = make_rig(SyntheticOptions(kind="bar", seed=8, n_frames=3))
    srv = Server(tmp_path / "data", env={"GMAC_QUEUE_LENGTH": "1"}).start()
    try:
        r = httpx.post(srv.url + "/rigs", json={"cameras": cameras_of(scene), "reference": scene.reference})
        rig_id = r.json()["id"]
        codes, retry_after = [], []
        for f in scene.frames:
            data, files = raw_batch(f.images)
            resp = httpx.post(f"{srv.url}/rigs/{rig_id}/batches", data=data, files=files, timeout=120)
            codes.append(resp.status_code)
            retry_after.append(resp.headers.get("retry-after"))
        assert 202 in codes and 429 in codes, codes
        assert all(
            ra is not None and int(ra) >= 1 for c, ra in zip(codes, retry_after, strict=True) if c == 429
        )
        # while the first batch bootstraps, reads answer (the solver runs in another process): the
        # 404 below shows they were answered before the solve ended, not queued behind it
        t0 = time.perf_counter()
        info = httpx.get(f"{srv.url}/rigs/{rig_id}").json()
        calib = httpx.get(f"{srv.url}/rigs/{rig_id}/calibration")
        print(f"two reads during the bootstrap solve: {time.perf_counter() - t0:.3f} s")
        assert (
            info["queued"] >= 1
            and calib.status_code == 404
            and "no calibration yet" in calib.json()["detail"]
        )
        # the SDK retries on 429 until the queue drains
        with Client(srv.url, retries=60) as client:
            ack = client.submit_frames(
                rig_id, images={c: rgb(im) for c, im in scene.frames[2].images.items()}, t=2.0
            )
            assert ack.status == "queued"
    finally:
        srv.stop()


def test_api_key_guards_every_route_but_healthz(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", api_key="s3cret").start()
    try:
        assert httpx.get(srv.url + "/healthz").status_code == 200
        for path in ("/rigs", "/metrics", "/rigs/x", "/rigs/x/calibration"):
            r = httpx.get(srv.url + path)
            assert r.status_code == 401 and "X-API-Key" in r.json()["detail"], path
            assert httpx.get(srv.url + path, headers={"X-API-Key": "wrong"}).status_code == 401
        scene = make_rig(SyntheticOptions(kind="bar", seed=1, n_frames=1, width=64, height=48, fx=50.0))
        with Client(srv.url) as anonymous, pytest.raises(GmacError) as err:
            anonymous.create_rig(cameras=cameras_of(scene), reference=scene.reference)
        assert err.value.status_code == 401
        with Client(srv.url, api_key="s3cret") as client:
            rig = client.create_rig(cameras=cameras_of(scene), reference=scene.reference)
            assert [r.id for r in client.rigs()] == [rig.id]
            assert "gmac_rigs 1" in httpx.get(srv.url + "/metrics", headers={"X-API-Key": "s3cret"}).text
            client.delete_rig(rig.id)
            assert client.rigs() == []
    finally:
        srv.stop()
