"""Keys against the real server: hashed keys made with ``gmac keys``, each seeing only its own
tenant's rigs on every route, roles (read cannot write, only admin reads /metrics and /audit),
rotation without downtime, revocation at once, the audit record, and the laptop modes."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.app import openapi_document
from tests.servers import GMAC, Server

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")

W, H = 64, 48
K = [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]
RIG = {"cameras": [{"id": f"c{k}", "width": W, "height": H, "K": K} for k in range(2)], "reference": "c0"}
ADMIN = "admin-" + "x" * 40


def keys(data: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(GMAC), "keys", "--data-dir", str(data), *args], capture_output=True, text=True, timeout=600
    )


def new_key(data: Path, *args: str) -> tuple[str, str]:
    """(key, key id) of a key made by ``gmac keys create``."""
    out = keys(data, "create", *args)
    assert out.returncode == 0, out.stderr
    key = out.stdout.strip()
    key_id = out.stderr.split()[1]
    assert key.startswith(f"gmac_{key_id}_")
    return key, key_id


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("tenancy")
    key_file = root / "admin.key"
    key_file.write_text(ADMIN + "\n")
    srv = Server(root / "data", env={"GMAC_API_KEY_FILE": str(key_file)}).start()
    a, a_id = new_key(srv.data_dir, "--role", "write", "--name", "team a")
    b, _ = new_key(srv.data_dir, "--role", "write")
    tenant_a = next(
        line.split()[1] for line in keys(srv.data_dir, "list").stdout.splitlines() if line.startswith(a_id)
    )
    a_read, _ = new_key(srv.data_dir, "--role", "read", "--tenant", tenant_a)
    rig = httpx.post(srv.url + "/rigs", json=RIG, headers={"X-API-Key": a}).json()
    yield {"srv": srv, "a": a, "a_id": a_id, "b": b, "a_read": a_read, "rig": rig, "tenant_a": tenant_a}
    srv.stop()


def rig_routes() -> list[tuple[str, str]]:
    """Every (method, path) of the API that names a rig."""
    doc = openapi_document()
    return sorted((m.upper(), p) for p, ops in doc["paths"].items() if "{rig_id}" in p for m in ops)


def call(srv: Server, method: str, path: str, rig_id: str, key: str) -> httpx.Response:
    url = srv.url + path.replace("{rig_id}", rig_id).replace("{batch_id}", "0" * 32)
    kw: dict[str, Any] = {}
    if method == "POST":
        kw = {"data": {"meta": json.dumps({"t": 0.0})}, "files": [("image.c0", ("a.png", b"x", "image/png"))]}
    return httpx.request(method, url, headers={"X-API-Key": key}, timeout=120, **kw)


def test_keys_are_stored_hashed_and_listed_without_secrets(world: dict[str, Any]) -> None:
    data = world["srv"].data_dir
    with sqlite3.connect(data / "gmac.sqlite3") as db:
        dump = "\n".join(db.iterdump())
    for key in (world["a"], world["b"], world["a_read"]):
        secret = key.split("_", 2)[2]  # gmac_<hex id>_<secret> (the secret may hold "_" itself)
        assert key not in dump
        assert secret not in dump
    listing = keys(data, "list").stdout
    assert world["a_id"] in listing and "team a" in listing and world["a"] not in listing


def test_another_tenant_sees_none_of_a_rig_on_every_route(world: dict[str, Any]) -> None:
    srv, rig_id = world["srv"], world["rig"]["id"]
    routes = rig_routes()
    assert len(routes) >= 7  # rig, delete, batches (post, list, one), calibration, history, events
    for method, path in routes:
        r = call(srv, method, path, rig_id, world["b"])
        assert r.status_code == 404, (method, path, r.text)
        assert "unknown rig id" in r.json()["detail"], (method, path)
    assert httpx.get(srv.url + "/rigs", headers={"X-API-Key": world["b"]}).json()["rigs"] == []
    mine = httpx.get(srv.url + "/rigs", headers={"X-API-Key": world["a"]}).json()["rigs"]
    assert [r["id"] for r in mine] == [rig_id]
    assert httpx.get(f"{srv.url}/rigs/{rig_id}", headers={"X-API-Key": world["a"]}).status_code == 200


def test_a_read_key_reads_its_tenant_and_cannot_write(world: dict[str, Any]) -> None:
    srv, rig_id, key = world["srv"], world["rig"]["id"], world["a_read"]
    for method, path in rig_routes():
        r = call(srv, method, path, rig_id, key)
        if method == "GET":
            assert r.status_code in (200, 404), (method, path)
            if path == "/rigs/{rig_id}":
                assert r.status_code == 200
        else:
            assert r.status_code == 403 and "read-only" in r.json()["detail"], (method, path, r.text)
    r = httpx.post(srv.url + "/rigs", json=RIG, headers={"X-API-Key": key})
    assert r.status_code == 403
    assert httpx.get(f"{srv.url}/rigs/{rig_id}", headers={"X-API-Key": world["a"]}).status_code == 200


def test_only_admin_reads_metrics_and_audit(world: dict[str, Any]) -> None:
    srv = world["srv"]
    for key in (world["a"], world["a_read"]):
        for path in ("/metrics", "/audit"):
            assert httpx.get(srv.url + path, headers={"X-API-Key": key}).status_code == 403
    assert httpx.get(srv.url + "/metrics", headers={"X-API-Key": ADMIN}).status_code == 200
    everyone = httpx.get(srv.url + "/rigs", headers={"X-API-Key": ADMIN}).json()["rigs"]
    assert world["rig"]["id"] in [r["id"] for r in everyone]


def test_the_audit_record_says_who_created_wrote_and_deleted(world: dict[str, Any]) -> None:
    srv, a = world["srv"], world["a"]
    rig = httpx.post(srv.url + "/rigs", json=RIG, headers={"X-API-Key": a, "X-Request-ID": "audit-1"}).json()
    assert httpx.delete(f"{srv.url}/rigs/{rig['id']}", headers={"X-API-Key": a}).status_code == 204
    entries = httpx.get(srv.url + "/audit", headers={"X-API-Key": ADMIN}).json()["entries"]
    mine = [(e["action"], e["key_id"], e["tenant"]) for e in entries if e["rig_id"] == rig["id"]]
    assert mine == [
        ("rig.create", world["a_id"], world["tenant_a"]),
        ("rig.delete", world["a_id"], world["tenant_a"]),
    ]
    assert next(e["request_id"] for e in entries if e["rig_id"] == rig["id"]) == "audit-1"
    page = httpx.get(srv.url + "/audit?limit=1", headers={"X-API-Key": ADMIN}).json()
    assert len(page["entries"]) == 1 and page["next"] == page["entries"][0]["id"]


def test_rotation_without_downtime_then_revocation_at_once(world: dict[str, Any]) -> None:
    srv, rig_id = world["srv"], world["rig"]["id"]
    old, old_id = new_key(srv.data_dir, "--role", "write")
    mine = httpx.post(srv.url + "/rigs", json=RIG, headers={"X-API-Key": old}).json()["id"]
    new, _ = new_key(srv.data_dir, "--like", old_id)
    for key in (old, new):  # both work while clients move over
        assert httpx.get(f"{srv.url}/rigs/{mine}", headers={"X-API-Key": key}).status_code == 200
        assert httpx.get(f"{srv.url}/rigs/{rig_id}", headers={"X-API-Key": key}).status_code == 404
    assert keys(srv.data_dir, "revoke", old_id).returncode == 0
    assert httpx.get(f"{srv.url}/rigs/{mine}", headers={"X-API-Key": old}).status_code == 401
    assert httpx.get(f"{srv.url}/rigs/{mine}", headers={"X-API-Key": new}).status_code == 200
    again = keys(srv.data_dir, "revoke", old_id)
    assert again.returncode == 2 and "no active key" in again.stderr


def test_no_keys_is_open_until_the_first_key_is_made(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data").start()
    try:
        assert httpx.post(srv.url + "/rigs", json=RIG).status_code == 201
        key, _ = new_key(srv.data_dir, "--role", "admin")
        # the open state is re-checked every second: the first key applies within it
        deadline = time.monotonic() + 120  # a hang guard, not a speed check
        while httpx.get(srv.url + "/rigs").status_code != 401:
            assert time.monotonic() < deadline, "still open 120 s after the first key was made"
            time.sleep(0.1)
        assert len(httpx.get(srv.url + "/rigs", headers={"X-API-Key": key}).json()["rigs"]) == 1
    finally:
        srv.stop()
