"""Operating the service, against the real server: stalled uploads, Retry-After from the measured
drain rate with nothing written for a refused upload, idempotent replays, payload retention,
pagination, idle workers that come back, /readyz, access logs, and schema migrations."""

from __future__ import annotations

import fcntl
import json
import socket
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from service.store import RECORD_MAGIC, frame_record, unframe_record
from service.store.schema import head_revision
from tests.faults import held_worker, rot_payload
from tests.servers import GMAC, Server

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")

# what GMAC wrote before schema versions (PRAGMA user_version 0)
SCHEMA_V1 = """
CREATE TABLE rigs (id TEXT PRIMARY KEY, name TEXT, config TEXT NOT NULL, created REAL NOT NULL);
CREATE TABLE batches (
    id TEXT PRIMARY KEY, rig_id TEXT NOT NULL, idx INTEGER NOT NULL, t REAL NOT NULL,
    status TEXT NOT NULL, error TEXT, created REAL NOT NULL, applied_at REAL, stats TEXT,
    meta TEXT NOT NULL, idem TEXT, record_version INTEGER, UNIQUE (rig_id, idx), UNIQUE (rig_id, idem)
);
CREATE INDEX batches_queue ON batches (rig_id, status, idx);
CREATE TABLE calibrations (
    rig_id TEXT NOT NULL, version INTEGER NOT NULL, batch_idx INTEGER NOT NULL, created REAL NOT NULL,
    doc TEXT NOT NULL, PRIMARY KEY (rig_id, version)
);
CREATE TABLE events (
    rig_id TEXT NOT NULL, batch_idx INTEGER NOT NULL, type TEXT NOT NULL, camera TEXT NOT NULL,
    created REAL NOT NULL
);
"""
W, H = 64, 48
K = [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]
RIG = {"cameras": [{"id": f"c{k}", "width": W, "height": H, "K": K} for k in range(2)], "reference": "c0"}


def noise_png(seed: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8))
    assert ok
    return bytes(buf.tobytes())


def post(url: str, rig_id: str, meta: dict[str, Any], seed: int) -> httpx.Response:
    files = [(f"image.c{k}", (f"c{k}.png", noise_png(seed + k), "image/png")) for k in range(2)]
    return httpx.post(
        f"{url}/rigs/{rig_id}/batches", data={"meta": json.dumps(meta)}, files=files, timeout=120
    )


def post_failing(srv: Server, rig_id: str, meta: dict[str, Any], seed: int) -> httpx.Response:
    """A batch acknowledged, then rotted on disk before its worker reads it: the worker fails it at
    once (every image is decoded before 202, so bad pixels cannot be sent)."""
    with held_worker(srv.data_dir, rig_id):
        r = post(srv.url, rig_id, meta, seed)
        if r.status_code == 202 and r.json()["status"] == "queued":
            rot_payload(srv.data_dir, rig_id, r.json()["batch_id"], "image.c0.png", seed)
    return r


def until(what: Callable[[], Any], timeout: float, message: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = what()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError(f"{message} (not within {timeout} s)")


def metric(url: str, name: str) -> float:
    for line in httpx.get(url + "/metrics").text.splitlines():
        sample, _, value = line.rpartition(" ")
        if sample == name:
            return float(value)
    raise AssertionError(f"{name} not in /metrics")


def test_a_stalled_upload_is_answered_408(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", env={"GMAC_REQUEST_TIMEOUT_S": "1"}).start()
    try:
        rig_id = httpx.post(srv.url + "/rigs", json=RIG).json()["id"]
        with socket.create_connection(("127.0.0.1", srv.port), timeout=120) as sock:
            head = (
                f"POST /rigs/{rig_id}/batches HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n"
                "Content-Type: multipart/form-data; boundary=b\r\n\r\n--b\r\n"
            )
            sock.sendall(head.encode())  # ... and then nothing more
            answer = b""
            while b"\r\n\r\n" not in answer or not answer.rstrip().endswith(b"}"):
                data = sock.recv(65536)
                if not data:
                    break
                answer += data
        assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
        assert b"the upload stalled" in answer
        assert httpx.get(f"{srv.url}/rigs/{rig_id}").json()["batches"] == 0
    finally:
        srv.stop()


def test_retry_after_follows_the_drain_rate_and_a_full_queue_writes_nothing(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", env={"GMAC_QUEUE_LENGTH": "1"}).start()
    try:
        rig_id = httpx.post(srv.url + "/rigs", json=RIG).json()["id"]
        rig_dir = srv.data_dir / "rigs" / rig_id
        # the rig's past: three batches finished 7 s apart
        now = time.time()
        with sqlite3.connect(srv.data_dir / "gmac.sqlite3") as db:
            for k in range(3):
                db.execute(
                    "INSERT INTO batches (id, rig_id, idx, t, status, created, applied_at, meta, attempts) "
                    "VALUES (?, ?, ?, 0, 'failed', 0, ?, '{}', 1)",
                    (f"past{k}", rig_id, k, now - 14 + 7 * k),
                )
        # hold the rig's worker lock: its worker waits, so the queue stays full
        with open(rig_dir / "worker.lock", "a+") as lock:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
            first = post(srv.url, rig_id, {"t": 0.0}, 1)
            assert first.status_code == 202
            refused = post(srv.url, rig_id, {"t": 1.0}, 3)
            assert refused.status_code == 429 and refused.headers["retry-after"] == "7", refused.headers
            assert "already waiting" in refused.json()["detail"]
            assert [p.stem for p in (rig_dir / "batches").glob("*.payload")] == [first.json()["batch_id"]]
            assert metric(srv.url, "gmac_batches_rejected_total") == 1
    finally:
        srv.stop()


def test_replays_retention_pagination_idle_workers_and_access_logs(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", env={"GMAC_WORKER_IDLE_S": "1"}).start()
    try:
        rig_id = httpx.post(srv.url + "/rigs", json=RIG).json()["id"]
        payloads = srv.data_dir / "rigs" / rig_id / "batches"
        first = post_failing(srv, rig_id, {"t": 0.0, "idempotency_key": "k1"}, 10)
        assert first.status_code == 202 and first.json()["status"] == "queued"
        bid = first.json()["batch_id"]
        until(lambda: httpx.get(f"{srv.url}/rigs/{rig_id}").json()["failed"] == 1, 600, "batch 0 failed")
        # a replay answers the batch's current status; different content under the key is refused
        again = post(srv.url, rig_id, {"t": 0.0, "idempotency_key": "k1"}, 10)
        assert again.status_code == 202 and again.json() == {**first.json(), "status": "failed"}
        other = post(srv.url, rig_id, {"t": 0.0, "idempotency_key": "k1"}, 99)
        assert other.status_code == 409 and bid in other.json()["detail"]
        assert httpx.get(f"{srv.url}/rigs/{rig_id}").json()["batches"] == 1
        # the finished batch's payload goes (retention 0), its row stays
        until(lambda: not list(payloads.glob("*.payload")), 300, "the payload deleted")
        assert httpx.get(f"{srv.url}/rigs/{rig_id}/batches/{bid}").json()["status"] == "failed"
        # the idle worker exits, and comes back for the next batches
        until(lambda: metric(srv.url, "gmac_workers") == 0, 300, "the idle worker exited")
        for k in (1, 2):
            assert post_failing(srv, rig_id, {"t": float(k)}, 10 + 2 * k).status_code == 202
        until(lambda: httpx.get(f"{srv.url}/rigs/{rig_id}").json()["failed"] == 3, 600, "batches 1-2 failed")
        # pages
        page = httpx.get(f"{srv.url}/rigs/{rig_id}/events?limit=2").json()
        assert [e["batch"] for e in page["events"]] == [0, 1] and page["next"] == page["events"][-1]["id"]
        rest = httpx.get(f"{srv.url}/rigs/{rig_id}/events?limit=2&after={page['next']}").json()
        assert [e["batch"] for e in rest["events"]] == [2] and rest["next"] is None
        batches = httpx.get(f"{srv.url}/rigs/{rig_id}/batches?limit=2&status=failed").json()
        assert [b["index"] for b in batches["batches"]] == [0, 1] and batches["next"] == 1
        tail = httpx.get(f"{srv.url}/rigs/{rig_id}/batches?after=1").json()
        assert [b["index"] for b in tail["batches"]] == [2] and tail["next"] is None
        assert httpx.get(f"{srv.url}/rigs/{rig_id}/events?limit=0").status_code == 422
        # one JSON access line per request, with the request id the client gave
        httpx.get(f"{srv.url}/rigs/{rig_id}", headers={"X-Request-ID": "req-7"})

        def access_lines() -> list[dict[str, Any]]:
            return [json.loads(x) for x in srv.log_text().splitlines() if x.startswith('{"ts"')]

        # the line is written once the answer has gone out
        until(lambda: any(x["request_id"] == "req-7" for x in access_lines()), 300, "the access line")
        lines = access_lines()
        mine = [x for x in lines if x["request_id"] == "req-7"]
        assert len(mine) == 1 and mine[0]["route"] == "/rigs/{rig_id}" and mine[0]["status"] == 200
        assert {x["status"] for x in lines} >= {201, 202, 409}
    finally:
        srv.stop()


def test_readyz_checks_the_store(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data").start()
    try:
        ready = httpx.get(srv.url + "/readyz")
        assert ready.status_code == 200
        assert ready.json() == {
            "status": "ready",
            "checks": {"store": "writable", "data_dir_lock": "held", "workers": "startable"},
        }
        (srv.data_dir / ".ready-probe").mkdir()  # the probe file cannot be written
        broken = httpx.get(srv.url + "/readyz")
        assert broken.status_code == 503 and "store: not writable" in broken.json()["detail"]
        assert httpx.get(srv.url + "/healthz").status_code == 200  # alive, not ready
        (srv.data_dir / ".ready-probe").rmdir()
        assert httpx.get(srv.url + "/readyz").status_code == 200
    finally:
        srv.stop()


def test_a_version_1_database_is_migrated_forward(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    with sqlite3.connect(data / "gmac.sqlite3") as db:  # what GMAC wrote before schema versions
        db.executescript(SCHEMA_V1)
        db.execute(
            "INSERT INTO rigs (id, name, config, created) VALUES ('r1', 'old', ?, 0)",
            (json.dumps({**RIG, "prior": "features", "name": "old"}),),
        )
        db.execute(
            "INSERT INTO batches (id, rig_id, idx, t, status, created, meta) "
            "VALUES ('b1', 'r1', 0, 0, 'failed', 0, '{}')"
        )
    (data / "rigs" / "r1" / "batches").mkdir(parents=True)
    srv = Server(data).start()
    try:
        rigs = httpx.get(srv.url + "/rigs").json()["rigs"]
        assert [(r["id"], r["failed"]) for r in rigs] == [("r1", 1)]
        assert httpx.get(srv.url + "/rigs/r1/batches/b1").json()["attempts"] == 0
    finally:
        srv.stop()
    with sqlite3.connect(data / "gmac.sqlite3") as db:
        assert db.execute("SELECT version_num FROM alembic_version").fetchone()[0] == head_revision()
        assert db.execute("PRAGMA user_version").fetchone()[0] == 3  # a GMAC before Alembic refuses it
        db.execute("UPDATE alembic_version SET version_num = 'f00d'")  # a revision of a newer GMAC
    newer = Server(data)
    with pytest.raises(RuntimeError, match="newer than this GMAC"):
        newer.start(timeout=300)


def test_record_files_carry_a_format_version() -> None:
    framed = frame_record(b"PK engine bytes")
    assert framed.startswith(RECORD_MAGIC + b"\x01")
    assert unframe_record(framed, "r") == b"PK engine bytes"
    assert unframe_record(b"PK legacy", "r") == b"PK legacy"  # files from before the format byte
    with pytest.raises(ValueError, match="record format 9 unknown"):
        unframe_record(RECORD_MAGIC + b"\x09rest", "r")
