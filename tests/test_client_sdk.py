"""Tests of the Python SDK (``gmac_client``) without the real service.

Argument checks run against a client pointed at a port nothing listens on (127.0.0.1:9), so any
request would fail with a connection error instead of the expected argument error. Retries,
idempotency keys, ``wait`` and the asyncio client run against a tiny real HTTP server started
here with the standard library, which answers as ``service/API.md`` says.
"""

from __future__ import annotations

import asyncio
import email.parser
import email.policy
import io
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from gmac_client import (
    AsyncClient,
    BatchAck,
    Calibration,
    Client,
    GmacArgumentError,
    GmacError,
    Rig,
    encode_batch,
)
from gmac_client._base import retry_after_s

W, H = 8, 6
K = [[10.0, 0.0, 4.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]]
RIG_DOC: dict[str, Any] = {
    "id": "r1",
    "name": None,
    "cameras": [
        {"id": "cam0", "width": W, "height": H, "K": K},
        {"id": "cam1", "width": W, "height": H, "K": K},
    ],
    "reference": "cam0",
    "prior": "scene",
    "created": 1700000000.0,
    "batches": 0,
    "applied": 0,
    "failed": 0,
    "version": 0,
}
ACK = {"batch_id": "b0", "rig_id": "r1", "index": 0, "status": "queued"}
UNUSED = "http://127.0.0.1:9"


def _rot_z(deg: float, t: tuple[float, float, float] = (0.1, -0.2, 0.3)) -> np.ndarray:
    a = np.deg2rad(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = t
    return T


def _frames(seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in ("cam0", "cam1")}
    depths = {c: rng.uniform(0.0, 5.0, (H, W)).astype(np.float32) for c in ("cam0", "cam1")}
    depths["cam1"][0, 0] = 0.0  # no depth there
    return images, depths


# -- a tiny real HTTP server ----------------------------------------------------------------------
@dataclass
class Seen:
    method: str
    path: str
    headers: dict[str, str]
    body: bytes

    def multipart(self) -> tuple[dict[str, Any], dict[str, tuple[str, bytes]]]:
        """``(meta, {field: (filename, bytes)})`` of a multipart upload."""
        head = f"Content-Type: {self.headers['content-type']}\r\n\r\n".encode()
        msg = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(head + self.body)
        meta: dict[str, Any] = {}
        files: dict[str, tuple[str, bytes]] = {}
        for part in msg.iter_parts():
            name = str(part.get_param("name", header="content-disposition"))
            payload = part.get_payload(decode=True)
            assert isinstance(payload, bytes)
            filename = part.get_filename()
            if filename is None:
                assert name == "meta"
                meta = json.loads(payload)
            else:
                files[name] = (filename, payload)
        return meta, files


Answer = tuple[int, dict[str, str], Any]


class FakeServer(ThreadingHTTPServer):
    """Answers scripted per ``(method, path)``: a list is answered in order (its last answer
    repeats), a callable is called with the request; status 0 hangs up without answering."""

    daemon_threads = True

    def __init__(self, port: int = 0) -> None:
        super().__init__(("127.0.0.1", port), _Handler)
        self.routes: dict[tuple[str, str], list[Answer] | Callable[[Seen], Answer]] = {}
        self.seen: list[Seen] = []
        self.lock = threading.Lock()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"

    def answer(self, req: Seen) -> Answer:
        with self.lock:
            self.seen.append(req)
            route = self.routes.get((req.method, req.path))
            if route is None:
                return 404, {}, {"detail": f"{req.path}: not found"}
            if callable(route):
                return route(req)
            return route.pop(0) if len(route) > 1 else route[0]

    def requests(self, method: str, path: str) -> list[Seen]:
        return [r for r in self.seen if r.method == method and r.path == path]


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: FakeServer

    def _handle(self) -> None:
        n = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(n) if n else b""
        headers = {k.lower(): v for k, v in self.headers.items()}
        status, extra, payload = self.server.answer(Seen(self.command, self.path, headers, body))
        if status == 0:  # lose the answer: hang up without responding
            self.close_connection = True
            return
        data = b"" if payload is None else json.dumps(payload).encode()
        self.send_response(status)
        for k, v in extra.items():
            self.send_header(k, v)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self) -> None:
        self._handle()

    def do_POST(self) -> None:
        self._handle()

    def do_DELETE(self) -> None:
        self._handle()

    def log_message(self, format: str, *args: Any) -> None:
        pass


def _start(port: int = 0) -> FakeServer:
    srv = FakeServer(port)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True).start()
    return srv


@pytest.fixture
def server() -> Iterator[FakeServer]:
    srv = _start()
    srv.routes[("GET", "/rigs/r1")] = [(200, {}, RIG_DOC)]
    yield srv
    srv.shutdown()
    srv.server_close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _offline_client() -> Client:
    """A client whose every request would fail (nothing listens on port 9), knowing rig r1."""
    client = Client(UNUSED, retries=0, backoff_s=0.0, timeout=2.0)
    client.remember_rig(Rig.model_validate(RIG_DOC))
    return client


# -- (0) the public names -------------------------------------------------------------------------
def test_public_names() -> None:
    import gmac_client

    for name in ("Client", "AsyncClient", "GmacError", "GmacArgumentError", "Rig", "BatchAck", "BatchStatus"):
        assert name in gmac_client.__all__
    assert issubclass(GmacArgumentError, GmacError) and issubclass(GmacArgumentError, ValueError)
    err = GmacError(422, "meta.t: expected a finite number")
    assert err.status_code == 422 and err.message == "meta.t: expected a finite number"
    assert "422" in str(err) and "meta.t: expected a finite number" in str(err)


# -- (1) argument checks, before anything is sent -------------------------------------------------
def _bad_cases() -> list[tuple[str, dict[str, Any], str]]:
    images, depths = _frames()
    scaled = _rot_z(30) @ np.diag([1.1, 1.0, 1.0, 1.0])
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    last_row = _rot_z(10)
    last_row[3] = [0.0, 0.0, 0.1, 1.0]
    nan_pose = _rot_z(10)
    nan_pose[0, 3] = np.nan
    neg, nan_d = depths["cam1"].copy(), depths["cam1"].copy()
    neg[1, 1], nan_d[2, 2] = -0.5, np.nan
    png_ok, png_small = cv2.imencode(".png", images["cam1"][:3, :4])
    assert png_ok
    return [
        ("image float", {"images": {**images, "cam0": images["cam0"].astype(np.float32)}}, "images['cam0']"),
        ("image rgba", {"images": {**images, "cam0": np.zeros((H, W, 4), np.uint8)}}, "images['cam0']"),
        ("image list", {"images": {**images, "cam0": images["cam0"].tolist()}}, "images['cam0']"),
        ("image 1d", {"images": {**images, "cam0": np.zeros(W * H, np.uint8)}}, "images['cam0']"),
        ("image bytes", {"images": {**images, "cam1": b"not an image"}}, "images['cam1']"),
        (
            "image bytes size",
            {"images": {**images, "cam1": png_small.tobytes()}},
            "images['cam1']: size is 4x3",
        ),
        ("image size", {"images": {**images, "cam1": images["cam1"][:, :5]}}, "images['cam1']: size is 5x6"),
        ("images empty", {"images": {}}, "images:"),
        ("images not dict", {"images": [images["cam0"]]}, "images:"),
        (
            "image unknown camera",
            {"images": {**images, "cam9": images["cam0"]}},
            "images: unknown camera ids ['cam9']",
        ),
        (
            "image missing camera",
            {"images": {"cam0": images["cam0"]}},
            "images: missing an image for cameras ['cam1']",
        ),
        ("depth negative", {"images": images, "depths": {"cam1": neg}}, "depths['cam1']"),
        ("depth nan", {"images": images, "depths": {"cam1": nan_d}}, "depths['cam1']"),
        ("depth inf", {"images": images, "depths": {"cam0": np.full((H, W), np.inf)}}, "depths['cam0']"),
        (
            "depth 3d",
            {"images": images, "depths": {"cam0": np.zeros((H, W, 1), np.float32)}},
            "depths['cam0']",
        ),
        (
            "depth uint16",
            {"images": images, "depths": {"cam0": np.zeros((H, W), np.uint16)}},
            "depths['cam0']",
        ),
        (
            "depth size",
            {"images": images, "depths": {"cam0": np.zeros((H + 1, W), np.float32)}},
            "depths['cam0']",
        ),
        (
            "depth unknown camera",
            {"images": images, "depths": {"camX": depths["cam0"]}},
            "depths: unknown camera",
        ),
        ("prior scaled", {"images": images, "priors": {"cam1": scaled}}, "priors['cam1']"),
        ("prior mirror", {"images": images, "priors": {"cam1": mirror}}, "priors['cam1']"),
        ("prior last row", {"images": images, "priors": {"cam1": last_row}}, "priors['cam1']"),
        ("prior nan", {"images": images, "priors": {"cam1": nan_pose}}, "priors['cam1']"),
        ("prior shape", {"images": images, "priors": {"cam1": np.eye(4)[:3]}}, "priors['cam1']"),
        ("prior text", {"images": images, "priors": {"cam1": "identity"}}, "priors['cam1']"),
        ("prior unknown camera", {"images": images, "priors": {"camX": np.eye(4)}}, "priors: unknown camera"),
        ("t nan", {"images": images, "t": float("nan")}, "t:"),
        ("t inf", {"images": images, "t": float("inf")}, "t:"),
        ("t text", {"images": images, "t": "0.5"}, "t:"),
        ("t none", {"images": images, "t": None}, "t:"),
        ("t bool", {"images": images, "t": True}, "t:"),
        ("color order", {"images": images, "color_order": "rgba"}, "color_order"),
    ]


@pytest.mark.parametrize("label, kwargs, named", _bad_cases(), ids=[c[0] for c in _bad_cases()])
def test_bad_arguments_raise_before_sending(label: str, kwargs: dict[str, Any], named: str) -> None:
    with _offline_client() as client, pytest.raises(GmacArgumentError) as info:
        client.submit_frames("r1", **kwargs)
    err = info.value
    assert err.status_code == 0 and issubclass(type(err), ValueError)
    assert named in err.message, err.message
    assert "expected" in err.message or "unknown" in err.message or "missing" in err.message


def test_offline_client_would_fail_on_any_request() -> None:
    """The control for the test above: a valid batch does reach for the (absent) service."""
    images, depths = _frames()
    with _offline_client() as client, pytest.raises(GmacError) as info:
        client.submit_frames("r1", images=images, depths=depths, t=0.0, priors={"cam1": _rot_z(20)})
    assert type(info.value) is GmacError and info.value.status_code == 0


def test_rig_independent_checks_come_before_fetching_the_rig() -> None:
    images, _ = _frames()
    with Client(UNUSED, retries=0) as client, pytest.raises(GmacArgumentError, match="t:"):
        client.submit_frames("never-seen", images=images, t=float("nan"))
    with Client(UNUSED, retries=0) as client, pytest.raises(GmacArgumentError, match="rig_id"):
        client.submit_frames("", images=images)


def test_create_rig_arguments_checked_before_sending() -> None:
    cams = RIG_DOC["cameras"]
    with Client(UNUSED, retries=0) as client:
        for kwargs, named in (
            ({"cameras": cams, "reference": "cam7"}, "reference"),
            ({"cameras": cams, "reference": "cam0", "prior": "magic"}, "prior"),
            ({"cameras": [cams[0], cams[0]], "reference": "cam0"}, "cameras[1].id"),
            ({"cameras": [{**cams[0], "id": "bad id!"}], "reference": "cam0"}, "cameras[0].id"),
            ({"cameras": [{**cams[0], "width": 0}], "reference": "cam0"}, "cameras[0].width"),
            ({"cameras": [{**cams[0], "K": [[1, 0], [0, 1]]}], "reference": "cam0"}, "cameras[0].K"),
            ({"cameras": [], "reference": "cam0"}, "cameras"),
        ):
            with pytest.raises(GmacArgumentError) as info:
                client.create_rig(**kwargs)
            assert info.value.message.startswith(named), info.value.message


# -- (2) the multipart encoding -------------------------------------------------------------------
def test_encode_batch_round_trips() -> None:
    images, depths = _frames(1)
    depths64 = {"cam0": depths["cam0"].astype(np.float64)}  # float64 input is sent as float32
    priors = {"cam0": np.eye(4), "cam1": _rot_z(25)}
    meta, files = encode_batch(RIG_DOC["cameras"], images, depths64, t=1.25, priors=priors, rig_id="r1")
    meta = json.loads(json.dumps(meta))  # what travels is JSON
    assert meta["t"] == 1.25
    assert isinstance(meta["idempotency_key"], str) and len(meta["idempotency_key"]) == 32
    for cid, T in priors.items():
        np.testing.assert_array_equal(np.asarray(meta["priors"][cid]), T)
    by_field = {name: spec for name, spec in files}
    assert set(by_field) == {"image.cam0", "image.cam1", "depth.cam0"}
    for cid, rgb in images.items():
        filename, data, ctype = by_field[f"image.{cid}"]
        assert (filename, ctype) == (f"{cid}.png", "image/png")
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert bgr is not None
        np.testing.assert_array_equal(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), rgb)
    filename, data, ctype = by_field["depth.cam0"]
    assert filename == "cam0.npy"
    back = np.load(io.BytesIO(data), allow_pickle=False)
    assert back.dtype == np.float32 and back.shape == (H, W)
    np.testing.assert_array_equal(back, depths["cam0"])


def test_encode_batch_bgr_gray_and_bytes() -> None:
    images, _ = _frames(2)
    gray = images["cam1"][..., 0].copy()
    jpeg_ok, jpeg = cv2.imencode(".jpg", images["cam1"])
    assert jpeg_ok
    meta, files = encode_batch(RIG_DOC["cameras"], {"cam0": images["cam0"], "cam1": gray}, color_order="bgr")
    assert "priors" not in meta
    by_field = {name: spec for name, spec in files}
    bgr = cv2.imdecode(np.frombuffer(by_field["image.cam0"][1], np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(bgr, images["cam0"])  # BGR in, BGR stored
    back = cv2.imdecode(np.frombuffer(by_field["image.cam1"][1], np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(back, gray)
    _, files = encode_batch(RIG_DOC["cameras"], {"cam0": images["cam0"], "cam1": jpeg.tobytes()})
    by_field = {name: spec for name, spec in files}
    assert by_field["image.cam1"] == ("cam1.jpg", jpeg.tobytes(), "image/jpeg")  # sent as-is
    keys = {encode_batch(RIG_DOC["cameras"], images)[0]["idempotency_key"] for _ in range(3)}
    assert len(keys) == 3


# -- (3) connection failures ----------------------------------------------------------------------
def test_closed_port_raises_status_0_after_retries() -> None:
    url = f"http://127.0.0.1:{_free_port()}"
    start = time.monotonic()
    with Client(url, retries=1, backoff_s=0.01) as client:
        with pytest.raises(GmacError) as info:
            client.rig("r1")
        assert type(info.value) is GmacError and info.value.status_code == 0
        assert "2 attempts" in info.value.message
        assert client.healthz() is False
    took = time.monotonic() - start
    print(f"closed port: 2 attempts and a health probe answered in {took:.3f} s")
    assert took < 60, took  # a hang guard: a refused connection must not wait out a timeout


# -- (4) retries, Retry-After, idempotency keys ---------------------------------------------------
def test_retry_after_parsing() -> None:
    def ra(value: str | None) -> float:
        headers = {} if value is None else {"Retry-After": value}
        return retry_after_s(httpx.Response(429, headers=headers))

    assert ra("0") == 0.0 and ra("2.5") == 2.5 and ra(None) == 1.0 and ra("soon") == 1.0
    assert ra("100") == 10.0 and ra("-3") == 0.0
    assert ra("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0  # an HTTP date in the past


def test_429_is_retried_with_the_same_idempotency_key(server: FakeServer) -> None:
    busy = (429, {"Retry-After": "0"}, {"detail": "queue full for rig r1"})
    server.routes[("POST", "/rigs/r1/batches")] = [busy, busy, (202, {}, ACK)]
    images, depths = _frames(3)
    with Client(server.url, api_key="s3cret", backoff_s=0.01) as client:
        ack = client.submit_frames("r1", images=images, depths=depths, t=2.0, priors={"cam1": _rot_z(5)})
        assert isinstance(ack, BatchAck) and ack.batch_id == "b0" and ack.index == 0
        posts = server.requests("POST", "/rigs/r1/batches")
        assert len(posts) == 3
        metas = [p.multipart()[0] for p in posts]
        assert len({m["idempotency_key"] for m in metas}) == 1
        assert metas[0]["t"] == 2.0
        _, files = posts[-1].multipart()
        assert set(files) == {"image.cam0", "image.cam1", "depth.cam0", "depth.cam1"}
        assert files["depth.cam1"][0] == "cam1.npy"
        np.testing.assert_array_equal(np.load(io.BytesIO(files["depth.cam1"][1])), depths["cam1"])
        # the rig was fetched once for its cameras, and the key goes on every request
        assert len(server.requests("GET", "/rigs/r1")) == 1
        assert all(r.headers.get("x-api-key") == "s3cret" for r in server.seen)
        client.submit_frames("r1", images=images, t=3.0)  # a new call, a new key
        keys = {p.multipart()[0]["idempotency_key"] for p in server.requests("POST", "/rigs/r1/batches")}
        assert len(keys) == 2 and len(server.requests("GET", "/rigs/r1")) == 1


def test_lost_answer_is_retried_with_the_same_idempotency_key(server: FakeServer) -> None:
    server.routes[("POST", "/rigs/r1/batches")] = [(0, {}, None), (202, {}, ACK)]
    images, _ = _frames()
    with Client(server.url, backoff_s=0.01) as client:
        assert client.submit_frames("r1", images=images, t=4.0).batch_id == "b0"
    posts = server.requests("POST", "/rigs/r1/batches")
    assert len(posts) == 2
    assert posts[0].multipart()[0]["idempotency_key"] == posts[1].multipart()[0]["idempotency_key"]


def test_429_gives_up_after_the_cap(server: FakeServer) -> None:
    server.routes[("POST", "/rigs/r1/batches")] = [(429, {"Retry-After": "0"}, {"detail": "queue full"})]
    images, _ = _frames()
    with Client(server.url, retries=2) as client, pytest.raises(GmacError) as info:
        client.submit_frames("r1", images=images)
    assert (info.value.status_code, info.value.message) == (429, "queue full")
    assert len(server.requests("POST", "/rigs/r1/batches")) == 3


def test_422_is_not_retried(server: FakeServer) -> None:
    detail = "image.cam1: expected a PNG or JPEG image of 8x6"
    server.routes[("POST", "/rigs/r1/batches")] = [(422, {}, {"detail": detail}), (202, {}, ACK)]
    images, _ = _frames()
    with Client(server.url, backoff_s=0.01) as client, pytest.raises(GmacError) as info:
        client.submit_frames("r1", images=images)
    assert (info.value.status_code, info.value.message) == (422, detail)
    assert "422" in str(info.value) and detail in str(info.value)
    assert len(server.requests("POST", "/rigs/r1/batches")) == 1


def _calibration_doc() -> dict[str, Any]:
    cam = {"sigma_rot_deg": 0.1, "sigma_trans_m": None, "cov": np.eye(6).tolist(), "note": "kept"}
    return {
        "format": "gmac-calibration/1",
        "reference": "cam0",
        "cameras": {
            "cam0": {**cam, "T_ref_cam": np.eye(4).tolist()},
            "cam1": {**cam, "T_ref_cam": _rot_z(15).tolist()},
        },
        "prior_source": "scene",
        "stats": {"batches": 1, "version": 1, "events": 0, "rmse_px": 0.4},
        "solver": {"iterations": 7},
        "version": 1,
        "rig_id": "r1",
    }


def test_wait_then_calibration(server: FakeServer) -> None:
    pending = {**RIG_DOC, "batches": 2, "applied": 1}
    settled = {**RIG_DOC, "batches": 2, "applied": 1, "failed": 1, "version": 1}
    server.routes[("GET", "/rigs/r1")] = [(200, {}, pending), (200, {}, pending), (200, {}, settled)]
    doc = _calibration_doc()
    server.routes[("GET", "/rigs/r1/calibration")] = [(200, {}, doc)]
    with Client(server.url) as client:
        cal = client.wait("r1", timeout=120.0, poll_s=0.01)
        assert isinstance(cal, Calibration) and cal.model_dump() == doc
        np.testing.assert_allclose(cal.T_ref_cam("cam1"), _rot_z(15))
        assert len(server.requests("GET", "/rigs/r1")) == 3
        server.routes[("GET", "/rigs/r1")] = [(200, {}, pending)]
        with pytest.raises(GmacError) as info:
            client.wait("r1", timeout=0.1, poll_s=0.02)
        assert info.value.status_code == 408 and info.value.message.startswith("wait:")


def test_wait_rides_out_a_restarting_server() -> None:
    port = _free_port()
    started: list[FakeServer] = []

    def start_late() -> None:
        time.sleep(0.3)
        srv = _start(port)
        srv.routes[("GET", "/rigs/r1")] = [(200, {}, {**RIG_DOC, "batches": 1, "applied": 1, "version": 1})]
        srv.routes[("GET", "/rigs/r1/calibration")] = [(200, {}, _calibration_doc())]
        started.append(srv)

    thread = threading.Thread(target=start_late)
    thread.start()
    try:
        with Client(f"http://127.0.0.1:{port}", retries=0) as client:
            assert client.wait("r1", timeout=120.0, poll_s=0.05).version == 1
    finally:
        thread.join()
        for srv in started:
            srv.shutdown()
            srv.server_close()


def test_submit_scene(server: FakeServer, tmp_path: Path) -> None:
    from gmac_graph.io.scene import Camera, Frame, Scene, load_scene, write_scene

    rng = np.random.default_rng(4)
    cams = [Camera(id=c, width=W, height=H, K=np.asarray(K)) for c in ("cam0", "cam1")]
    frames = [
        Frame(
            t=0.5 * n,
            images={c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in ("cam0", "cam1")},
            depths={c: rng.uniform(0.5, 3.0, (H, W)) for c in ("cam0", "cam1")},
        )
        for n in range(2)
    ]
    priors = {"cam0": np.eye(4), "cam1": _rot_z(12)}
    write_scene(
        Scene(reference="cam0", depth_scale=1000.0, cameras=cams, frames=frames, priors=priors), tmp_path
    )
    scene = load_scene(tmp_path)
    counter = iter(range(10))

    def ack(req: Seen) -> Answer:
        n = next(counter)
        return 202, {}, {**ACK, "batch_id": f"b{n}", "index": n}

    server.routes[("POST", "/rigs/r1/batches")] = ack
    with Client(server.url) as client:
        acks = client.submit_scene("r1", tmp_path)
        assert [a.index for a in acks] == [0, 1]
        posts = [p.multipart() for p in server.requests("POST", "/rigs/r1/batches")]
        assert [m["t"] for m, _ in posts] == [0.0, 0.5]
        assert "priors" in posts[0][0] and "priors" not in posts[1][0]
        np.testing.assert_allclose(np.asarray(posts[0][0]["priors"]["cam1"]), _rot_z(12))
        for (_, files), frame in zip(posts, scene.frames, strict=True):
            for cid in ("cam0", "cam1"):
                bgr = cv2.imdecode(np.frombuffer(files[f"image.{cid}"][1], np.uint8), cv2.IMREAD_COLOR)
                np.testing.assert_array_equal(bgr, frame.images[cid])
                # the scene's 16-bit PNG goes as it is, with the scene's depth scale
                raw = cv2.imdecode(np.frombuffer(files[f"depth.{cid}"][1], np.uint8), cv2.IMREAD_UNCHANGED)
                assert raw.dtype == np.uint16
                np.testing.assert_allclose(raw / 1000.0, frame.depths[cid], atol=1e-9)
            assert posts[0][0]["depth_scale"] == {"cam0": 1000.0, "cam1": 1000.0}
        other = {
            **RIG_DOC,
            "id": "r2",
            "cameras": [{**RIG_DOC["cameras"][0], "id": "camA"}, RIG_DOC["cameras"][1]],
        }
        client.remember_rig(Rig.model_validate(other))
        with pytest.raises(GmacArgumentError, match="path: the scene's cameras"):
            client.submit_scene("r2", tmp_path)
    assert len(server.requests("POST", "/rigs/r1/batches")) == 2
    assert not server.requests("POST", "/rigs/r2/batches")


def test_the_sdk_reads_a_scene_without_the_library(tmp_path: Path) -> None:
    """``prepare_scene`` in a fresh interpreter imports neither ``gmac_graph`` nor OpenCV (the SDK
    stands on httpx and numpy)."""
    from gmac_graph.io.scene import Camera, Frame, Scene, write_scene

    rng = np.random.default_rng(5)
    cams = [Camera(id=c, width=W, height=H, K=np.asarray(K)) for c in ("cam0", "cam1")]
    images = {c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in ("cam0", "cam1")}
    frame = Frame(t=0.0, images=images, depths={})
    write_scene(Scene(reference="cam0", depth_scale=1000.0, cameras=cams, frames=[frame]), tmp_path)
    code = (
        "import json, sys\n"
        "from gmac_client._scene import prepare_scene\n"
        "from gmac_client.models import Rig\n"
        f"rig = Rig.model_validate(json.loads({json.dumps(json.dumps(RIG_DOC))}))\n"
        f"batches = prepare_scene({str(tmp_path)!r}, rig)\n"
        "assert len(batches) == 1 and sorted(batches[0].images) == ['cam0', 'cam1']\n"
        "print(sorted(m for m in sys.modules if m.startswith(('gmac_graph', 'cv2'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# -- (5) the asyncio client -----------------------------------------------------------------------
def test_async_client(server: FakeServer) -> None:
    busy = (429, {"Retry-After": "0"}, {"detail": "queue full"})
    server.routes[("POST", "/rigs/r1/batches")] = [
        busy,
        busy,
        (202, {}, ACK),
        (422, {}, {"detail": "meta: bad"}),
    ]
    server.routes[("GET", "/rigs/r1/calibration")] = [(200, {}, _calibration_doc())]
    images, depths = _frames(5)

    async def main() -> None:
        async with AsyncClient(server.url, api_key="k", backoff_s=0.01) as client:
            assert (await client.healthz()) is False  # the tiny server has no /healthz
            with pytest.raises(GmacArgumentError, match=r"depths\['cam0'\]"):
                await client.submit_frames("r1", images=images, depths={"cam0": -depths["cam0"] - 1})
            ack = await client.submit_frames("r1", images=images, depths=depths, t=1.0)
            assert ack.batch_id == "b0"
            with pytest.raises(GmacError) as info:
                await client.submit_frames("r1", images=images, t=2.0)
            assert (info.value.status_code, info.value.message) == (422, "meta: bad")
            server.routes[("GET", "/rigs/r1")] = [
                (200, {}, {**RIG_DOC, "batches": 1, "applied": 1, "version": 1})
            ]
            cal = await client.wait("r1", timeout=120.0, poll_s=0.01)
            assert cal.model_dump() == _calibration_doc()

    asyncio.run(main())
    posts = server.requests("POST", "/rigs/r1/batches")
    keys = [p.multipart()[0]["idempotency_key"] for p in posts]
    assert len(posts) == 4 and len(set(keys[:3])) == 1 and keys[3] != keys[0]
    assert all(r.headers.get("x-api-key") == "k" for r in server.seen)


# -- (6) one implementation behind both clients ----------------------------------------------------
def test_sync_and_async_clients_offer_the_same_methods() -> None:
    import inspect

    def public(cls: type) -> dict[str, Any]:
        return {n: f for n, f in inspect.getmembers(cls, inspect.isfunction) if not n.startswith("_")}

    sync, aio = public(Client), public(AsyncClient)
    assert set(sync) == set(aio)
    routes = {"create_rig", "rigs", "rig", "delete_rig", "submit_frames", "submit_scene", "batch"}
    routes |= {"calibration", "history", "events", "wait", "healthz", "close"}
    assert routes <= set(sync)
    for name in routes:
        assert inspect.signature(sync[name]) == inspect.signature(aio[name]), name
        assert inspect.iscoroutinefunction(aio[name]) and not inspect.iscoroutinefunction(sync[name]), name


def _history_entry(version: int) -> dict[str, Any]:
    return {
        "version": version,
        "batch_index": version - 1,
        "created": 1.0,
        "cameras": {"cam0": {"T_ref_cam": np.eye(4).tolist()}},
    }


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_both_clients_send_the_same_requests(server: FakeServer, kind: str) -> None:
    """The same script through either client: pagination followed, a lost answer retried, a 404
    answered with the service's detail, and the same requests on the wire."""
    history = "/rigs/r1/calibration/history"
    server.routes[("GET", f"{history}?after=0")] = [
        (0, {}, None),  # the first answer is lost: retried
        (200, {}, {"versions": [_history_entry(1), _history_entry(2)], "next": 2}),
    ]
    server.routes[("GET", f"{history}?after=2")] = [
        (200, {}, {"versions": [_history_entry(3)], "next": None})
    ]
    server.routes[("GET", "/rigs/r1/events?after=0")] = [
        (200, {}, {"events": [{"type": "camera_moved", "camera": "cam1", "batch": 3, "created": 2.0}]})
    ]
    server.routes[("DELETE", "/rigs/r1")] = [(204, {}, None)]

    async def script_async() -> tuple[list[int], list[str | None]]:
        async with AsyncClient(server.url, backoff_s=0.01) as client:
            versions = [h.version for h in await client.history("r1")]
            cams = [e.camera for e in await client.events("r1")]
            await client.delete_rig("r1")
            with pytest.raises(GmacError) as info:
                await client.batch("r1", "b9")
            assert info.value.status_code == 404 and "not found" in info.value.message
            return versions, cams

    def script_sync() -> tuple[list[int], list[str | None]]:
        with Client(server.url, backoff_s=0.01) as client:
            versions = [h.version for h in client.history("r1")]
            cams = [e.camera for e in client.events("r1")]
            client.delete_rig("r1")
            with pytest.raises(GmacError) as info:
                client.batch("r1", "b9")
            assert info.value.status_code == 404 and "not found" in info.value.message
            return versions, cams

    versions, cams = asyncio.run(script_async()) if kind == "async" else script_sync()
    assert versions == [1, 2, 3] and cams == ["cam1"]
    assert [(r.method, r.path) for r in server.seen] == [
        ("GET", f"{history}?after=0"),
        ("GET", f"{history}?after=0"),
        ("GET", f"{history}?after=2"),
        ("GET", "/rigs/r1/events?after=0"),
        ("DELETE", "/rigs/r1"),
        ("GET", "/rigs/r1/batches/b9"),
    ]


def test_the_sdk_distribution_needs_only_httpx_numpy_and_pydantic() -> None:
    """``clients/`` is a distribution of its own (``pip install ./clients``): what its modules import
    is the standard library, itself and the three dependencies its pyproject declares."""
    import ast
    import tomllib

    clients = Path(__file__).resolve().parents[1] / "clients"
    project = tomllib.loads((clients / "pyproject.toml").read_text())["project"]
    declared = {d.split(">")[0].split("=")[0].split("<")[0].strip() for d in project["dependencies"]}
    assert project["name"] == "gmac-client" and declared == {"httpx", "numpy", "pydantic"}
    imported: set[str] = set()
    for module in (clients / "gmac_client").glob("*.py"):
        for node in ast.walk(ast.parse(module.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
    assert {"httpx", "numpy", "pydantic", "gmac_client"} <= imported
    foreign = imported - set(sys.stdlib_module_names) - declared - {"gmac_client"}
    assert not foreign, foreign
