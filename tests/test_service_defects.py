"""The six defects of issue 13, each reproduced against the real server (uvicorn on 127.0.0.1, SQLite
on disk, worker processes): a failed prior batch of a scene rig (D1), DELETE racing POST (D2), a
corrupt measurement record (D3), two servers on one data directory (D4), server errors, a full disk
and a worker's failed write (D5), and what a key guards (D6)."""

from __future__ import annotations

import io
import json
import os
import random
import resource
import shutil
import signal
import sqlite3
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from gmac_client import BatchFailedError, Client

from tests.faults import held_worker, rot_payload
from tests.servers import GMAC, Server

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")

W, H = 64, 48
K = [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]
CAMS = [{"id": f"c{k}", "width": W, "height": H, "K": K} for k in range(3)]


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return bytes(buf.tobytes())


def noise(seed: int, w: int = W, h: int = H) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def garbage_png(w: int, h: int, seed: int) -> bytes:
    """A PNG whose every chunk has a valid CRC but whose pixel data is not zlib (refused before 202:
    every image is decoded)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    idat = np.random.default_rng(seed).bytes(200)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def garbage_images() -> dict[str, bytes]:
    return {c["id"]: garbage_png(W, H, k) for k, c in enumerate(CAMS)}


def files_of(images: dict[str, bytes]) -> list[Any]:
    return [(f"image.{c}", (f"{c}.png", data, "image/png")) for c, data in images.items()]


def post(url: str, rig_id: str, meta: dict[str, Any], images: dict[str, bytes], **kw: Any) -> httpx.Response:
    return httpx.post(
        f"{url}/rigs/{rig_id}/batches",
        data={"meta": json.dumps(meta)},
        files=files_of(images),
        timeout=120,
        **kw,
    )


def until(what: Callable[[], Any], timeout: float, message: str) -> Any:
    """Poll ``what`` until it returns something truthy (the deadline only bounds a hang)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = what()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError(f"{message} (not within {timeout} s)")


def metric(url: str, name: str, headers: dict[str, str] | None = None) -> float:
    """The value of the sample named exactly ``name`` (labels included) in /metrics."""
    text = httpx.get(url + "/metrics", headers=headers, timeout=60).text  # a hang guard
    for line in text.splitlines():
        sample, _, value = line.rpartition(" ")
        if sample == name:
            return float(value)
    raise AssertionError(f"{name} not in /metrics")


def batch_of(url: str, rig_id: str, batch_id: str) -> dict[str, Any]:
    return dict(httpx.get(f"{url}/rigs/{rig_id}/batches/{batch_id}").json())


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    srv = Server(tmp_path / "data").start()
    yield srv
    srv.stop()


# ----- solvable batches (a small synthetic rig) ---------------------------------------------------


def synthetic(seed: int = 3, n: int = 2) -> tuple[list[dict[str, Any]], list[dict[str, bytes]]]:
    """Cameras and ``n`` batches of PNG images (320x240) of a synthetic bar rig."""
    from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream

    stream = SyntheticStream(
        SyntheticOptions(kind="bar", seed=seed, n_frames=1, width=320, height=240, fx=262.5)
    )
    try:
        scene = stream.scene()
        cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]
        batches = []
        for k in range(n):
            frame, _ = stream.batch(k)
            batches.append({c: png(frame.images[c]) for c in scene.camera_ids})
    finally:
        stream.close()
    return cams, batches


# ----- D1 ------------------------------------------------------------------------------------------


def test_d1_scene_rig_whose_prior_batch_failed_is_not_solved_from_identity(server: Server) -> None:
    rig = httpx.post(server.url + "/rigs", json={"cameras": CAMS, "reference": "c0", "prior": "scene"}).json()
    priors = {c["id"]: np.eye(4).tolist() for c in CAMS}
    good = {c["id"]: png(noise(k)) for k, c in enumerate(CAMS)}
    # a garbage PNG is refused before 202 (issue 23), so batch 0 fails by rotting on disk after it
    with held_worker(server.data_dir, rig["id"]):
        assert post(server.url, rig["id"], {"t": 0.0, "priors": priors}, garbage_images()).status_code == 422
        first = post(server.url, rig["id"], {"t": 0.0, "priors": priors}, good)
        assert first.status_code == 202, first.text
        rot_payload(server.data_dir, rig["id"], first.json()["batch_id"], "image.c0.png")
    with Client(server.url) as client:  # accepted without priors: batch 0 may yet succeed
        ack = client.submit_frames(rig["id"], images=good, t=1.0)
        # the SDK's wait reports the failure of the batch it sent as soon as it happens
        with pytest.raises(BatchFailedError, match=r"meta\.priors: required") as failed:
            client.wait(rig["id"], timeout=600)
    assert failed.value.batch.batch_id == ack.batch_id
    second = httpx.Response(202, json={"batch_id": ack.batch_id})
    done = until(
        lambda: (r := httpx.get(f"{server.url}/rigs/{rig['id']}").json())["queued"] == 0 and r,
        600,
        "both batches finished",
    )
    assert done["failed"] == 2 and done["applied"] == 0 and done["version"] == 0
    s0 = batch_of(server.url, rig["id"], first.json()["batch_id"])
    s1 = batch_of(server.url, rig["id"], second.json()["batch_id"])
    assert s0["status"] == "failed" and "image.c0" in s0["error"]
    assert s1["status"] == "failed" and "meta.priors: required" in s1["error"], s1
    assert httpx.get(f"{server.url}/rigs/{rig['id']}/calibration").status_code == 404
    # with nothing applied and nothing waiting, the API asks for priors again at once
    third = post(server.url, rig["id"], {"t": 2.0}, good)
    assert third.status_code == 422 and "meta.priors" in third.json()["detail"]
    events = httpx.get(f"{server.url}/rigs/{rig['id']}/events").json()["events"]
    assert [e["type"] for e in events] == ["batch_failed", "batch_failed"]


# ----- D2 ------------------------------------------------------------------------------------------


def dangling_rows(data_dir: Path) -> int:
    with sqlite3.connect(data_dir / "gmac.sqlite3") as db:
        return int(
            db.execute("SELECT COUNT(*) FROM batches WHERE rig_id NOT IN (SELECT id FROM rigs)").fetchone()[0]
        )


def test_d2_delete_racing_post_never_500_and_leaves_no_queued_row(server: Server) -> None:
    images = {c["id"]: png(noise(k, 320, 240)) for k, c in enumerate(CAMS)}
    cams = [
        {**c, "width": 320, "height": 240, "K": [[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]]}
        for c in CAMS
    ]
    rng = random.Random(2)
    outcomes: list[tuple[int, int]] = []
    with httpx.Client(timeout=120) as http:
        for _ in range(12):
            rig_id = http.post(server.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
            got: dict[str, int] = {}
            delay = rng.uniform(0.0, 0.12)

            def upload(rig_id: str = rig_id, got: dict[str, int] = got) -> None:
                got["post"] = post(server.url, rig_id, {"t": 0.0}, images).status_code

            def delete(rig_id: str = rig_id, delay: float = delay, got: dict[str, int] = got) -> None:
                time.sleep(delay)
                got["delete"] = http.delete(f"{server.url}/rigs/{rig_id}").status_code

            threads = [threading.Thread(target=upload), threading.Thread(target=delete)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            outcomes.append((got["post"], got["delete"]))
            assert http.get(f"{server.url}/rigs/{rig_id}").status_code == 404
    assert all(p in (202, 404) and d == 204 for p, d in outcomes), outcomes
    assert dangling_rows(server.data_dir) == 0
    # no worker is left being restarted for a rig that is gone
    starts = metric(server.url, "gmac_worker_starts_total")
    time.sleep(2.5)  # the monitor looks every second
    assert metric(server.url, "gmac_worker_starts_total") == starts
    assert (
        'gmac_http_requests_total{method="POST",route="/rigs/{rig_id}/batches",status="500"}'
        not in httpx.get(server.url + "/metrics").text
    )


def test_d2_rows_left_by_the_old_race_are_purged_at_start(tmp_path: Path) -> None:
    """A queued row of a deleted rig (what the race left before the fix) no longer makes the monitor
    start a worker every second: the next start removes it."""
    data = tmp_path / "data"
    first = Server(data).start()
    first.stop()
    with sqlite3.connect(data / "gmac.sqlite3") as db:
        db.execute(
            "INSERT INTO batches (id, rig_id, idx, t, status, created, meta) "
            "VALUES ('b', 'gone', 0, 0, 'queued', 0, '{}')"
        )
    srv = Server(data).start()
    try:
        assert dangling_rows(data) == 0
        time.sleep(1.5)
        assert metric(srv.url, "gmac_worker_starts_total") == 0
        assert metric(srv.url, 'gmac_batches{status="queued"}') == 0
    finally:
        srv.stop()


# ----- D3 ------------------------------------------------------------------------------------------


def test_d3_a_corrupt_record_fails_the_batch_within_3_attempts_with_the_error(tmp_path: Path) -> None:
    cams, batches = synthetic(seed=3, n=2)
    srv = Server(tmp_path / "data", env={"GMAC_WORKER_IDLE_S": "1", "GMAC_MAX_ATTEMPTS": "3"}).start()
    try:
        rig_id = httpx.post(srv.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
        assert post(srv.url, rig_id, {"t": 0.0}, batches[0]).status_code == 202
        until(lambda: httpx.get(f"{srv.url}/rigs/{rig_id}").json()["applied"] == 1, 600, "batch 0 applied")
        # the idle worker exits, then its one record is truncated
        until(lambda: metric(srv.url, "gmac_workers") == 0, 300, "the idle worker exited")
        record = srv.data_dir / "rigs" / rig_id / "records" / "record-000000.npz"
        record.write_bytes(record.read_bytes()[:100])
        ack = post(srv.url, rig_id, {"t": 1.0}, batches[1])
        assert ack.status_code == 202
        bid = ack.json()["batch_id"]
        final = until(
            lambda: (b := batch_of(srv.url, rig_id, bid))["status"] != "queued" and b, 600, "batch 1 finished"
        )
        assert final["status"] == "failed" and final["attempts"] == 3, final
        assert "engine rebuild failed" in final["error"] and "record-000000" in final["error"], final
        # the third worker exits after failing the batch; the monitor reaps it within a second
        until(lambda: metric(srv.url, "gmac_worker_crashes_total") == 3, 300, "three worker exits counted")
        assert metric(srv.url, 'gmac_batches{status="failed"}') == 1
        events = httpx.get(f"{srv.url}/rigs/{rig_id}/events").json()["events"]
        assert [(e["type"], e["batch"]) for e in events] == [("batch_failed", 1)]
        assert "worker died (exit code 1)" in srv.log_text()
        # nothing is left to restart: the monitor stops
        until(lambda: metric(srv.url, "gmac_workers") == 0, 300, "no worker left")
        starts = metric(srv.url, "gmac_worker_starts_total")
        time.sleep(2.5)
        assert metric(srv.url, "gmac_worker_starts_total") == starts
    finally:
        srv.stop()


def children(pid: int) -> list[int]:
    """The live worker processes the server ``pid`` spawned."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) != pid or fields[0] == "Z":
            continue
        try:
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmdline:  # a worker, not multiprocessing's resource tracker
            out.append(int(stat.parent.name))
    return out


def test_d3_a_batch_whose_worker_dies_every_time_is_given_up_at_the_cap(tmp_path: Path) -> None:
    """SIGKILL of the worker while it applies the batch, at each of its attempts: the attempts are
    counted before they start, so the batch is given up with the reason instead of retried forever
    (a cap of 2 here, to keep the test short; the corrupt-record test above runs the default 3)."""
    cams, batches = synthetic(seed=5, n=1)
    srv = Server(tmp_path / "data", env={"GMAC_MAX_ATTEMPTS": "2"}).start()
    try:
        assert srv.proc is not None
        rig_id = httpx.post(srv.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
        bid = post(srv.url, rig_id, {"t": 0.0}, batches[0]).json()["batch_id"]
        for attempt in (1, 2):
            until(
                lambda n=attempt: batch_of(srv.url, rig_id, bid)["attempts"] == n, 600, f"attempt {attempt}"
            )
            pids = until(lambda: children(srv.proc.pid), 300, "the worker process")  # type: ignore[union-attr]
            assert len(pids) == 1
            os.kill(pids[0], signal.SIGKILL)
        final = until(
            lambda: (b := batch_of(srv.url, rig_id, bid))["status"] != "queued" and b,
            600,
            "the batch given up",
        )
        assert final["status"] == "failed" and final["attempts"] == 2, final
        assert final["error"].startswith("gave up after 2 attempts: the worker died (signal 9)"), final
        assert metric(srv.url, "gmac_worker_crashes_total") == 2
        assert httpx.get(f"{srv.url}/rigs/{rig_id}/calibration").status_code == 404
    finally:
        srv.stop()


# ----- D4 ------------------------------------------------------------------------------------------


def test_d4_a_second_server_on_the_same_data_directory_refuses_to_start(tmp_path: Path) -> None:
    data = tmp_path / "data"
    srv = Server(data, env={"GMAC_PAYLOAD_RETENTION_S": "-1", "GMAC_ORPHAN_AGE_S": "0"}).start()
    try:
        rig_id = httpx.post(srv.url + "/rigs", json={"cameras": CAMS, "reference": "c0"}).json()["id"]
        acks = []
        stop = threading.Event()

        def uploads() -> None:
            k = 0
            while not stop.is_set() and k < 40:
                images = {c["id"]: png(noise(100 + k + n)) for n, c in enumerate(CAMS)}
                r = post(srv.url, rig_id, {"t": float(k)}, images)
                if r.status_code == 202:
                    acks.append(r.json()["batch_id"])
                k += 1

        t = threading.Thread(target=uploads)
        t.start()
        try:
            # even with orphans swept at age 0, a refused server sweeps nothing (the soak and the
            # repro runs start it many times; once is enough here)
            second = Server(data, env={"GMAC_ORPHAN_AGE_S": "0"})
            with pytest.raises(RuntimeError, match="in use by another gmac server"):
                second.start(timeout=300)
        finally:
            stop.set()
            t.join()
        assert acks
        payloads = srv.data_dir / "rigs" / rig_id / "batches"
        assert all((payloads / f"{bid}.payload").is_file() for bid in acks)
        statuses = [batch_of(srv.url, rig_id, bid) for bid in acks]
        assert not any("FileNotFoundError" in (s["error"] or "") for s in statuses)
        assert httpx.get(srv.url + "/readyz").json()["checks"]["data_dir_lock"] == "held"
    finally:
        srv.stop()


def test_d4_orphans_are_swept_only_once_old(tmp_path: Path) -> None:
    data = tmp_path / "data"
    srv = Server(data).start()
    rig_id = httpx.post(srv.url + "/rigs", json={"cameras": CAMS, "reference": "c0"}).json()["id"]
    srv.stop()
    folder = data / "rigs" / rig_id / "batches"
    young, old = folder / "young.payload", folder / "old.payload"
    young.write_bytes(b"x")
    old.write_bytes(b"x")
    two_hours_ago = time.time() - 7200
    os.utime(old, (two_hours_ago, two_hours_ago))
    again = Server(data).start()
    try:
        assert young.is_file() and not old.exists()
    finally:
        again.stop()


# ----- D5 ------------------------------------------------------------------------------------------


def test_d5_a_server_error_is_json_and_counted(server: Server) -> None:
    rig_id = httpx.post(server.url + "/rigs", json={"cameras": CAMS, "reference": "c0"}).json()["id"]
    with sqlite3.connect(server.data_dir / "gmac.sqlite3") as db:  # a corrupt stored document
        db.execute(
            "INSERT INTO calibrations (rig_id, version, batch_idx, created, doc) "
            "VALUES (?, 1, 0, 0, '{not json')",
            (rig_id,),
        )
    r = httpx.get(f"{server.url}/rigs/{rig_id}/calibration", headers={"X-Request-ID": "trace-42"})
    assert r.status_code == 500 and r.headers["content-type"] == "application/json"
    assert "internal error (request id trace-42)" in r.json()["detail"]
    assert r.headers["x-request-id"] == "trace-42"
    text = httpx.get(server.url + "/metrics").text
    assert 'gmac_http_requests_total{method="GET",route="/rigs/{rig_id}/calibration",status="500"} 1' in text
    assert "trace-42" in server.log_text() and "JSONDecodeError" in server.log_text()


def _limit_file_size() -> None:
    """Files of at most 512 KiB for the server and its workers: a real EFBIG on a bigger write, as
    a full disk gives ENOSPC (Python ignores SIGXFSZ)."""
    resource.setrlimit(resource.RLIMIT_FSIZE, (512 * 1024, 512 * 1024))


def test_d5_a_full_disk_answers_507_json_and_stores_nothing(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", preexec=_limit_file_size).start()
    try:
        cams = [
            {**c, "width": 320, "height": 240, "K": [[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]]}
            for c in CAMS
        ]
        rig_id = httpx.post(srv.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
        big = {c["id"]: png(noise(k, 320, 240)) for k, c in enumerate(CAMS)}  # ~690 KB in all
        assert sum(map(len, big.values())) > 512 * 1024
        r = post(srv.url, rig_id, {"t": 0.0}, big)
        assert r.status_code == 507 and "disk is full" in r.json()["detail"], r.text
        rig = httpx.get(f"{srv.url}/rigs/{rig_id}").json()
        assert rig["batches"] == 0
        assert list((srv.data_dir / "rigs" / rig_id / "batches").glob("*.payload")) == []
        text = httpx.get(srv.url + "/metrics").text
        assert 'route="/rigs/{rig_id}/batches",status="507"} 1' in text
    finally:
        srv.stop()


def test_d5_a_worker_write_error_is_retried_not_failed(tmp_path: Path) -> None:
    cams, batches = synthetic(seed=4, n=1)
    srv = Server(tmp_path / "data", env={"GMAC_MAX_ATTEMPTS": "5"}).start()
    try:
        rig_id = httpx.post(srv.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
        records = srv.data_dir / "rigs" / rig_id / "records"
        shutil.rmtree(records)
        records.write_bytes(b"")  # a file where the folder was: writing a record raises NotADirectoryError
        bid = post(srv.url, rig_id, {"t": 0.0}, batches[0]).json()["batch_id"]
        noted = until(
            lambda: (b := batch_of(srv.url, rig_id, bid))["error"] and b,
            600,
            "the failed write noted on the batch",
        )
        assert noted["status"] == "queued" and "attempt 1 of 5" in noted["error"]
        assert "NotADirectoryError" in noted["error"]
        records.unlink()
        records.mkdir()
        final = until(
            lambda: (b := batch_of(srv.url, rig_id, bid))["status"] != "queued" and b,
            600,
            "the batch finished",
        )
        assert final["status"] == "applied" and final["attempts"] >= 2, final
        assert httpx.get(f"{srv.url}/rigs/{rig_id}/calibration").json()["version"] == 1
    finally:
        srv.stop()


# ----- D6 ------------------------------------------------------------------------------------------


def peak_rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM")


def test_d6_docs_need_the_key_and_a_keyless_body_is_refused_before_it_is_parsed(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", api_key="s3cret").start()
    try:
        for path in ("/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect"):
            r = httpx.get(srv.url + path)
            assert r.status_code == 401 and "X-API-Key" in r.json()["detail"], path
        assert httpx.get(srv.url + "/openapi.json", headers={"X-API-Key": "s3cret"}).status_code == 200
        assert httpx.get(srv.url + "/readyz").status_code == 200
        assert srv.proc is not None
        before = peak_rss_kb(srv.proc.pid)
        body = (
            b'{"cameras": ['
            + b'{"id": "c", "width": 64, "height": 48, "K": [[1,0,0],[0,1,0],[0,0,1]]},' * 660_000
        )
        assert len(body) > 45_000_000
        r = httpx.post(
            srv.url + "/rigs", content=body, headers={"content-type": "application/json"}, timeout=120
        )
        assert r.status_code == 401
        r = httpx.post(
            srv.url + "/rigs/x/batches",
            content=io.BytesIO(body).read(),
            headers={"content-type": "multipart/form-data; boundary=b"},
            timeout=120,
        )
        assert r.status_code == 401
        grown_mb = (peak_rss_kb(srv.proc.pid) - before) / 1024
        assert grown_mb < 40, f"the server's peak memory grew by {grown_mb:.0f} MB for refused bodies"
    finally:
        srv.stop()


def test_d6_an_empty_api_key_is_refused_not_open(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", env={"GMAC_API_KEY": ""})
    with pytest.raises(RuntimeError, match="GMAC_API_KEY is set but empty"):
        srv.start(timeout=300)
