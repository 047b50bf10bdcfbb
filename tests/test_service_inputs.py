"""The bad-input catalogue, against the real server (uvicorn on 127.0.0.1, SQLite on disk): each
case gets a 4xx whose message names the field and what was expected, and changes no state."""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from tests.servers import GMAC, Server

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")

W, H = 64, 48
K = [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]
CAMS = [{"id": f"c{k}", "width": W, "height": H, "K": K} for k in range(3)]
LIMIT = 2_000_000


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("service-inputs")
    env = {"GMAC_MAX_REQUEST_BYTES": str(LIMIT), "GMAC_MAX_CAMERAS": "4", "GMAC_MAX_PIXELS": "100000"}
    srv = Server(root / "data", env=env).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def rig(server: Server) -> dict[str, Any]:
    r = httpx.post(server.url + "/rigs", json={"cameras": CAMS, "reference": "c0", "prior": "features"})
    assert r.status_code == 201, r.text
    return dict(r.json())


@pytest.fixture(scope="module")
def scene_rig(server: Server) -> dict[str, Any]:
    r = httpx.post(server.url + "/rigs", json={"cameras": CAMS, "reference": "c0", "prior": "scene"})
    assert r.status_code == 201, r.text
    return dict(r.json())


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return bytes(buf.tobytes())


def npy(arr: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, arr, allow_pickle=False)
    return b.getvalue()


def image(w: int = W, h: int = H) -> bytes:
    return png(np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8))


def depth16(w: int = W, h: int = H) -> bytes:
    return png(np.full((h, w), 2000, dtype=np.uint16))


def valid_parts() -> dict[str, Any]:
    """A valid batch as multipart parts: name -> (filename, bytes) or a plain string."""
    parts: dict[str, Any] = {"meta": json.dumps({"t": 0.0})}
    for cam in CAMS:
        parts[f"image.{cam['id']}"] = (f"{cam['id']}.png", image())
        parts[f"depth.{cam['id']}"] = (f"{cam['id']}.png", depth16())
    return parts


def post_batch(server: Server, rig_id: str, parts: dict[str, Any]) -> httpx.Response:
    data = {k: v for k, v in parts.items() if isinstance(v, str)}
    files = [
        (k, (v[0], v[1], "application/octet-stream")) for k, v in parts.items() if not isinstance(v, str)
    ]
    return httpx.post(f"{server.url}/rigs/{rig_id}/batches", data=data, files=files, timeout=120)


def state(server: Server) -> list[Any]:
    """Everything a request could change: every rig with its batch counts."""
    return [
        (r["id"], r["batches"], r["applied"] + r["failed"] + r["queued"])
        for r in httpx.get(server.url + "/rigs").json()["rigs"]
    ]


def edit_parts(**changes: Any) -> Callable[[], dict[str, Any]]:
    def make() -> dict[str, Any]:
        parts = valid_parts()
        for k, v in changes.items():
            if v is None:
                parts.pop(k.replace("__", "."), None)
            else:
                parts[k.replace("__", ".")] = v
        return parts

    return make


def meta(**fields: Any) -> str:
    return json.dumps({"t": 0.0, **fields})


RIG_CASES: list[tuple[str, Any, int, str]] = [
    ("no cameras", {"reference": "c0"}, 422, "cameras"),
    ("one camera", {"cameras": CAMS[:1], "reference": "c0"}, 422, "at least 2"),
    (
        "too many cameras",
        {"cameras": [{**CAMS[0], "id": f"x{k}"} for k in range(5)], "reference": "x0"},
        422,
        "at most 4",
    ),
    ("duplicate id", {"cameras": [CAMS[0], CAMS[0]], "reference": "c0"}, 422, "duplicate camera id"),
    ("bad id", {"cameras": [{**CAMS[0], "id": "a b"}, CAMS[1]], "reference": "c1"}, 422, "cameras[0].id"),
    (
        "id with a trailing newline",
        {"cameras": [{**CAMS[0], "id": "c0\n"}, CAMS[1]], "reference": "c1"},
        422,
        "cameras[0].id",
    ),
    (
        "K not 3x3",
        {"cameras": [{**CAMS[0], "K": [[1, 0], [0, 1]]}, CAMS[1]], "reference": "c0"},
        422,
        "cameras[0].K",
    ),
    (
        "K singular",
        {"cameras": [{**CAMS[0], "K": [[0, 0, 1], [0, 0, 1], [0, 0, 1]]}, CAMS[1]], "reference": "c0"},
        422,
        "singular",
    ),
    (
        "K not numbers",
        {"cameras": [{**CAMS[0], "K": [["a", 0, 1], [0, 1, 1], [0, 0, 1]]}, CAMS[1]], "reference": "c0"},
        422,
        "cameras.0.K",
    ),
    (
        "width too small",
        {"cameras": [{**CAMS[0], "width": 0}, CAMS[1]], "reference": "c0"},
        422,
        "cameras[0].width",
    ),
    (
        "too many pixels",
        {"cameras": [{**CAMS[0], "width": 1000, "height": 1000}, CAMS[1]], "reference": "c0"},
        422,
        "pixels",
    ),
    (
        "lens folding over inside the image",
        {"cameras": [CAMS[0], {**CAMS[1], "dist": [-0.9, 0, 0, 0, 0]}], "reference": "c0"},
        422,
        "not monotonic over the image",
    ),
    (
        "fisheye with 5 coefficients",
        {
            "cameras": [{**CAMS[0], "dist": [0, 0, 0, 0, 0], "dist_model": "fisheye"}, CAMS[1]],
            "reference": "c0",
        },
        422,
        "(camera c0)",
    ),
    (
        "unknown lens model",
        {"cameras": [{**CAMS[0], "dist": [0, 0, 0, 0], "dist_model": "kb9"}, CAMS[1]], "reference": "c0"},
        422,
        "dist_model",
    ),
    (
        "depth sensor without T_color_depth",
        {"cameras": [{**CAMS[0], "depth": {"width": W, "height": H, "K": K}}, CAMS[1]], "reference": "c0"},
        422,
        "cameras[0].depth.T_color_depth",
    ),
    ("unknown reference", {"cameras": CAMS, "reference": "c9"}, 422, "reference"),
    ("unknown prior", {"cameras": CAMS, "reference": "c0", "prior": "colmap"}, 422, "prior"),
    ("unknown field", {"cameras": CAMS, "reference": "c0", "colour": "red"}, 422, "colour"),
]


@pytest.mark.parametrize(("name", "body", "status", "expected"), RIG_CASES, ids=[c[0] for c in RIG_CASES])
def test_bad_rig_definitions(
    server: Server, rig: dict[str, Any], name: str, body: Any, status: int, expected: str
) -> None:
    before = state(server)
    r = httpx.post(server.url + "/rigs", json=body)
    assert r.status_code == status, r.text
    assert expected in r.json()["detail"], r.json()
    assert state(server) == before


def test_a_lens_coefficient_beyond_the_float_range_is_refused(server: Server) -> None:
    before = state(server)
    body = json.dumps({"cameras": [CAMS[0], {**CAMS[1], "dist": [0.1, 0, 0, 0, 0]}], "reference": "c0"})
    body = body.replace("[0.1, 0, 0, 0, 0]", "[0.1, 1e999, 0, 0, 0]")  # JSON reads it as inf
    r = httpx.post(server.url + "/rigs", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert (
        "cameras[1].dist: expected finite numbers" in r.json()["detail"]
        and "(camera c1)" in r.json()["detail"]
    )
    assert state(server) == before


def test_a_rig_keeps_its_lenses(server: Server) -> None:
    lens = {"dist": [0.02, -0.006, 0.001, -0.0002], "dist_model": "fisheye"}
    depth = {
        "width": 32,
        "height": 24,
        "K": [[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]],
        "T_color_depth": np.eye(4).tolist(),
    }
    body = {"cameras": [{**CAMS[0], **lens}, {**CAMS[1], "depth": depth}], "reference": "c0"}
    r = httpx.post(server.url + "/rigs", json=body)
    assert r.status_code == 201, r.text
    cams = r.json()["cameras"]
    assert cams[0]["dist"] == lens["dist"] and cams[0]["dist_model"] == "fisheye"
    assert cams[1]["depth"]["width"] == 32 and cams[1].get("dist") is None


def test_a_second_meta_part_is_refused(server: Server, rig: dict[str, Any]) -> None:
    before = state(server)
    parts = valid_parts()
    files = [
        (k, (v[0], v[1], "application/octet-stream")) for k, v in parts.items() if not isinstance(v, str)
    ]
    data = {"meta": [meta(), json.dumps({"t": 5.0})]}
    r = httpx.post(f"{server.url}/rigs/{rig['id']}/batches", data=data, files=files, timeout=120)
    assert r.status_code == 422 and "meta: sent twice" in r.json()["detail"], r.text
    assert state(server) == before


def test_malformed_json_rig(server: Server, rig: dict[str, Any]) -> None:
    before = state(server)
    r = httpx.post(
        server.url + "/rigs", content=b'{"cameras": [', headers={"content-type": "application/json"}
    )
    assert r.status_code == 400 and "not valid JSON" in r.json()["detail"]
    assert state(server) == before


BATCH_CASES: list[tuple[str, Callable[[], dict[str, Any]], int, str]] = [
    ("meta missing", edit_parts(meta=None), 422, "meta: required"),
    ("meta not JSON", edit_parts(meta="{t: 0"), 422, "meta: not valid JSON"),
    ("meta t missing", edit_parts(meta=json.dumps({})), 422, "meta.t"),
    ("meta t not a number", edit_parts(meta=json.dumps({"t": "noon"})), 422, "meta.t"),
    ("meta unknown field", edit_parts(meta=meta(colour=1)), 422, "meta.colour"),
    (
        "depth scale denormal",
        edit_parts(meta=meta(depth_scale={"c1": 1e-320})),
        422,
        "meta.depth_scale.c1: expected a positive number of 0.001 to 1e+09",
    ),
    ("unknown camera", edit_parts(image__c9=("c9.png", image())), 422, "image.c9: unknown camera"),
    ("missing camera image", edit_parts(image__c2=None), 422, "image.c2: missing"),
    ("unexpected field", edit_parts(extra=("x.bin", b"123")), 422, "extra: unexpected field"),
    ("truncated PNG", edit_parts(image__c1=("c1.png", image()[:200])), 422, "image.c1"),
    (
        "not an image",
        edit_parts(image__c1=("c1.png", b"GIF89a....")),
        422,
        "image.c1: expected a PNG or JPEG",
    ),
    (
        "truncated JPEG",
        edit_parts(
            image__c1=("c1.jpg", cv2.imencode(".jpg", np.zeros((H, W, 3), np.uint8))[1].tobytes()[:-40])
        ),
        422,
        "image.c1",
    ),
    ("wrong image size", edit_parts(image__c1=("c1.png", image(32, 24))), 422, "image.c1: expected 64x48"),
    (
        "depth 8-bit",
        edit_parts(depth__c1=("c1.png", png(np.full((H, W), 9, np.uint8)))),
        422,
        "depth.c1: expected a 16-bit",
    ),
    (
        "depth colour",
        edit_parts(depth__c1=("c1.png", png(np.zeros((H, W, 3), np.uint16)))),
        422,
        "depth.c1: expected a 16-bit",
    ),
    (
        "depth NaN",
        edit_parts(depth__c1=("c1.npy", npy(np.full((H, W), np.nan, np.float32)))),
        422,
        "depth.c1: expected finite",
    ),
    (
        "depth inf",
        edit_parts(depth__c1=("c1.npy", npy(np.full((H, W), np.inf, np.float32)))),
        422,
        "depth.c1: expected finite",
    ),
    (
        "depth negative",
        edit_parts(depth__c1=("c1.npy", npy(np.full((H, W), -1.0, np.float32)))),
        422,
        "non-negative",
    ),
    ("depth integer npy", edit_parts(depth__c1=("c1.npy", npy(np.ones((H, W), np.int32)))), 422, "float32"),
    ("depth wrong size", edit_parts(depth__c1=("c1.png", depth16(32, 24))), 422, "depth.c1: expected 64x48"),
    ("depth garbage", edit_parts(depth__c1=("c1.bin", b"\x00\x01\x02")), 422, "depth.c1"),
    (
        "depth scale zero",
        edit_parts(meta=meta(depth_scale={"c1": 0})),
        422,
        "meta.depth_scale.c1: expected a positive",
    ),
    ("depth scale negative", edit_parts(meta=meta(depth_scale={"c1": -5})), 422, "meta.depth_scale.c1"),
    (
        "depth scale unknown camera",
        edit_parts(meta=meta(depth_scale={"c7": 1000})),
        422,
        "meta.depth_scale.c7",
    ),
    (
        "prior not 4x4",
        edit_parts(meta=meta(priors={"c1": [[1, 0], [0, 1]], "c2": np.eye(4).tolist()})),
        422,
        "meta.priors.c1",
    ),
    (
        "prior not rigid",
        edit_parts(meta=meta(priors={"c1": (2 * np.eye(4)).tolist(), "c2": np.eye(4).tolist()})),
        422,
        "meta.priors.c1",
    ),
    ("prior unknown camera", edit_parts(meta=meta(priors={"c5": np.eye(4).tolist()})), 422, "meta.priors.c5"),
    (
        "prior missing camera",
        edit_parts(meta=meta(priors={"c1": np.eye(4).tolist()})),
        422,
        "meta.priors: no prior for camera(s) c2",
    ),
]


@pytest.mark.parametrize(("name", "make", "status", "expected"), BATCH_CASES, ids=[c[0] for c in BATCH_CASES])
def test_bad_batches(
    server: Server,
    rig: dict[str, Any],
    name: str,
    make: Callable[[], dict[str, Any]],
    status: int,
    expected: str,
) -> None:
    before = state(server)
    r = post_batch(server, rig["id"], make())
    assert r.status_code == status, r.text
    assert expected in r.json()["detail"], r.json()
    assert state(server) == before


def test_not_multipart(server: Server, rig: dict[str, Any]) -> None:
    before = state(server)
    r = httpx.post(f"{server.url}/rigs/{rig['id']}/batches", json={"t": 0})
    assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
    r = httpx.post(
        f"{server.url}/rigs/{rig['id']}/batches",
        content=b'--xx\r\nContent-Disposition: form-data; name="meta"\r\n\r\n{}',
        headers={"content-type": "multipart/form-data; boundary=yy"},
    )
    assert (400 <= r.status_code < 500 and "meta" in r.json()["detail"]) or "multipart" in r.json()["detail"]
    assert state(server) == before


def test_oversize_body(server: Server, rig: dict[str, Any]) -> None:
    before = state(server)
    parts = valid_parts()
    parts["image.c1"] = ("c1.png", b"\x89PNG\r\n\x1a\n" + bytes(LIMIT + 10))
    r = post_batch(server, rig["id"], parts)
    assert r.status_code == 413 and "exceeds the limit" in r.json()["detail"]

    # a body streamed without Content-Length is counted as it arrives
    def chunks() -> Iterator[bytes]:
        yield b'--b\r\nContent-Disposition: form-data; name="image.c1"; filename="c1.png"\r\n\r\n'
        for _ in range(30):
            yield bytes(100_000)

    r = httpx.post(
        f"{server.url}/rigs/{rig['id']}/batches",
        content=chunks(),
        headers={"content-type": "multipart/form-data; boundary=b"},
    )
    assert r.status_code == 413
    assert state(server) == before


def test_unknown_ids_and_isolation(server: Server, rig: dict[str, Any], scene_rig: dict[str, Any]) -> None:
    before = state(server)
    for path in (
        "/rigs/nope",
        "/rigs/nope/calibration",
        "/rigs/nope/events",
        "/rigs/nope/calibration/history",
    ):
        r = httpx.get(server.url + path)
        assert r.status_code == 404 and "nope" in r.json()["detail"]
    assert post_batch(server, "nope", valid_parts()).status_code == 404
    assert httpx.delete(server.url + "/rigs/nope").status_code == 404
    # a batch of one rig is not visible through another
    ack = post_batch(server, rig["id"], valid_parts())
    assert ack.status_code == 202, ack.text
    bid = ack.json()["batch_id"]
    assert httpx.get(f"{server.url}/rigs/{rig['id']}/batches/{bid}").status_code == 200
    r = httpx.get(f"{server.url}/rigs/{scene_rig['id']}/batches/{bid}")
    assert r.status_code == 404 and bid in r.json()["detail"]
    after = state(server)
    assert [x for x in after if x[0] != rig["id"]] == [x for x in before if x[0] != rig["id"]]


def test_scene_prior_rig_needs_priors_on_its_first_batch(server: Server, scene_rig: dict[str, Any]) -> None:
    before = state(server)
    r = post_batch(server, scene_rig["id"], valid_parts())
    assert r.status_code == 422 and "meta.priors: required on the first batch" in r.json()["detail"]
    assert state(server) == before


def test_idempotent_retries_store_once(server: Server, tmp_path: Path) -> None:
    r = httpx.post(server.url + "/rigs", json={"cameras": CAMS, "reference": "c0"})
    rig_id = r.json()["id"]
    parts = valid_parts()
    parts["meta"] = meta(idempotency_key="k-1")
    a = post_batch(server, rig_id, parts)
    b = post_batch(server, rig_id, parts)
    assert a.status_code == b.status_code == 202
    assert a.json() == b.json()
    assert httpx.get(f"{server.url}/rigs/{rig_id}").json()["batches"] == 1


def test_openapi_documents_every_route_with_errors(server: Server) -> None:
    doc = httpx.get(server.url + "/openapi.json").json()
    paths = doc["paths"]
    for path, method, codes in [
        ("/rigs", "post", {"201", "400", "401", "413", "422"}),
        ("/rigs/{rig_id}", "get", {"200", "401", "404"}),
        ("/rigs/{rig_id}", "delete", {"204", "401", "404"}),
        ("/rigs/{rig_id}/batches", "post", {"202", "400", "401", "404", "413", "415", "422", "429"}),
        ("/rigs/{rig_id}/batches/{batch_id}", "get", {"200", "401", "404"}),
        ("/rigs/{rig_id}/calibration", "get", {"200", "401", "404"}),
        ("/rigs/{rig_id}/calibration/history", "get", {"200", "401", "404"}),
        ("/rigs/{rig_id}/events", "get", {"200", "401", "404"}),
        ("/metrics", "get", {"200", "401"}),
        ("/healthz", "get", {"200"}),
    ]:
        assert codes <= set(paths[path][method]["responses"]), (path, method)
    assert "multipart/form-data" in paths["/rigs/{rig_id}/batches"]["post"]["requestBody"]["content"]
