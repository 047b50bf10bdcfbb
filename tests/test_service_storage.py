"""Issue 23's storage defects, against the real server (uvicorn on 127.0.0.1, SQLite on disk,
worker processes): server restarts while a worker starts (5), a full disk (6), and a DELETE racing
uploads (7, first part)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import random
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.servers import GMAC, Server
from tests.test_service_defects import CAMS, batch_of, metric, noise, png, post, until

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")


def rig_batches(url: str, rig_id: str) -> list[dict[str, Any]]:
    return list(httpx.get(f"{url}/rigs/{rig_id}/batches", timeout=10).json()["batches"])


def total_attempts(url: str, rig_id: str) -> int:
    try:
        return sum(int(b["attempts"]) for b in rig_batches(url, rig_id))
    except httpx.HTTPError:
        return -1


# ----- 5: an attempt is spent only by a worker that really tried ---------------------------------


def test_d5_server_killed_3_times_while_a_worker_starts_fails_no_good_batch(tmp_path: Path) -> None:
    """kill -9 of the server as soon as a worker claims a batch, three times, with a new good batch
    each time (the rig has three records, so each new worker rebuilds the engine first): every
    batch is applied, each on one attempt (the orphaned worker finishes the batch it claimed).
    Before the fix the claim came before the rebuild and the orphans exited without the work: a
    batch spent 3 attempts."""
    from gmac_client import Client

    cams, batches = small_rig(seed=6, n=6)  # colour and depth: a solvable batch every time
    env = {"GMAC_WORKER_IDLE_S": "1", "GMAC_MAX_ATTEMPTS": "3"}
    data = tmp_path / "data"
    srv = Server(data, env=env).start()
    servers = [srv]

    def submit(url: str, k: int) -> None:
        with Client(url) as client:
            assert client.submit_frames(rig_id, **batches[k]).index == k

    try:
        rig_id = httpx.post(srv.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
        for k in range(3):
            submit(srv.url, k)
        until(lambda: httpx.get(f"{srv.url}/rigs/{rig_id}").json()["applied"] == 3, 300, "3 applied")
        until(lambda: metric(srv.url, "gmac_workers") == 0, 60, "the idle worker exited")
        kills = 0
        for k in range(3, 6):
            seen = total_attempts(srv.url, rig_id)
            submit(srv.url, k)
            # the new worker's claim (a spawn, the lease, then the claim): kill at once
            until(lambda s=seen, u=srv.url: total_attempts(u, rig_id) > s, 300, "a worker claimed a batch")
            srv.kill()
            kills += 1
            srv = Server(data, env=env).start()
            servers.append(srv)
        assert kills == 3
        final = until(
            lambda: (r := httpx.get(f"{srv.url}/rigs/{rig_id}").json())["queued"] == 0 and r,
            300,
            "every batch finished",
        )
        rows = rig_batches(srv.url, rig_id)
        why = [(b["index"], b["status"], b["attempts"], b["error"]) for b in rows]
        assert [(b["index"], b["status"]) for b in rows] == [(k, "applied") for k in range(6)], why
        assert all(b["attempts"] == 1 for b in rows), [(b["index"], b["attempts"], b["error"]) for b in rows]
        assert final["version"] == 6 and final["failed"] == 0
    finally:
        for s in servers:
            with contextlib.suppress(Exception):
                s.stop()


# ----- 6: a full disk or database waits, /readyz says so -----------------------------------------


@contextlib.contextmanager
def tmpfs(size_mb: int) -> Iterator[Path]:
    """A small tmpfs of its own (needs root; skips otherwise, saying so)."""
    where = Path(tempfile.mkdtemp(prefix="gmac-tmpfs-"))
    got = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(where)],
        capture_output=True,
        text=True,
        check=False,
    )
    if got.returncode != 0:
        where.rmdir()
        pytest.skip(f"cannot mount a tmpfs here (needs root): {got.stderr.strip() or got.returncode}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)
        with contextlib.suppress(OSError):
            where.rmdir()


def fill(folder: Path, leave: int) -> Path:
    """A ballast file that leaves ``leave`` bytes free on ``folder``'s file system."""
    ballast = folder / "ballast"
    top_up(ballast, leave)
    return ballast


def top_up(ballast: Path, leave: int) -> None:
    """Grow ``ballast`` until ``leave`` bytes are free on its file system (space that the server
    gives back, a WAL checkpoint say, is taken again)."""
    st = os.statvfs(ballast.parent)
    extra = st.f_bavail * st.f_frsize - leave
    if extra <= 0:
        return
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        os.posix_fallocate(fd, os.fstat(fd).st_size, extra)
    except OSError:
        pass  # the server took the space first: the next top-up tries again
    finally:
        os.close(fd)


@contextlib.contextmanager
def kept_full(folder: Path, leave: int) -> Iterator[Path]:
    """The file system of ``folder`` kept ``leave`` bytes short of full (topped up every 20 ms)
    until the block ends, then the ballast removed."""
    ballast = fill(folder, leave)
    stop = threading.Event()

    def keep() -> None:
        while not stop.wait(0.02):
            top_up(ballast, leave)

    thread = threading.Thread(target=keep, daemon=True)
    thread.start()
    try:
        yield ballast
    finally:
        stop.set()
        thread.join()
        ballast.unlink()


def small_rig(seed: int, n: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Cameras and ``n`` batches (colour and depth, 320x240) of a synthetic bar rig, for the SDK."""
    import numpy as np

    from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream

    stream = SyntheticStream(
        SyntheticOptions(kind="bar", seed=seed, n_frames=1, width=320, height=240, fx=262.5)
    )
    try:
        scene = stream.scene()
        cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]
        out = []
        for k in range(n):
            frame, _ = stream.batch(k)
            out.append(
                {
                    "images": {
                        c: np.ascontiguousarray(frame.images[c][:, :, ::-1]) for c in scene.camera_ids
                    },
                    "depths": {c: frame.depths[c].astype(np.float32) for c in scene.camera_ids},
                    "t": float(k),
                }
            )
    finally:
        stream.close()
    return cams, out


def test_d6_a_full_disk_keeps_a_good_batch_queued_and_readyz_says_why(tmp_path: Path) -> None:
    """The data directory on a 32 MB tmpfs; right after a batch is acknowledged (and before its
    worker may start: the test holds the rig's lease meanwhile) the disk is kept 32 KiB short of
    full (a 2-byte probe and the database's pages still fit, the batch's measurement record of
    ~170 KB does not; space the server gives back, such as a WAL checkpoint, is taken again):
    the batch waits, queued, on its first attempt, and /readyz answers 503 naming the disk; once
    space is back it is applied. Before the fix it was failed after 3 attempts while /readyz
    stayed 200."""
    from gmac_client import Client

    cams, batches = small_rig(seed=7, n=2)
    with tmpfs(32) as disk, contextlib.ExitStack() as full:
        env = {"GMAC_MIN_FREE_BYTES": str(4 * 1024 * 1024), "GMAC_WORKER_IDLE_S": "1"}
        srv = Server(disk / "data", env=env).start()
        try:
            assert httpx.get(srv.url + "/readyz").status_code == 200
            with Client(srv.url) as client:
                rig_id = client.create_rig(cameras=cams, reference="c0").id
                client.submit_frames(rig_id, **batches[0])
                client.wait(rig_id, timeout=300)
                until(lambda: metric(srv.url, "gmac_workers") == 0, 60, "the idle worker exited")
                # the rig's worker lease held here, so the next worker waits until the disk is full
                with open(srv.data_dir / "rigs" / rig_id / "worker.lock", "a+") as lock:
                    fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
                    bid = client.submit_frames(rig_id, **batches[1]).batch_id
                    full.enter_context(kept_full(disk, 32 * 1024))
            noted = until(
                lambda: ((b := batch_of(srv.url, rig_id, bid))["error"] or b["status"] != "queued") and b,
                120,
                "the wait noted",
            )
            ready = httpx.get(srv.url + "/readyz")
            assert ready.status_code == 503, ready.text
            assert "disk" in ready.json()["detail"] and "free" in ready.json()["detail"], ready.text
            time.sleep(12)  # long enough for 3 attempts with their backoffs
            now = batch_of(srv.url, rig_id, bid)
            assert now["status"] == "queued" and now["attempts"] == 1, now
            assert "waiting for storage" in now["error"], (noted, now)
            full.close()  # the ballast gone
            final = until(
                lambda: (b := batch_of(srv.url, rig_id, bid))["status"] != "queued" and b, 120, "applied"
            )
            assert final["status"] == "applied" and final["attempts"] == 1, final
            until(lambda: httpx.get(srv.url + "/readyz").status_code == 200, 30, "ready again")
            assert httpx.get(f"{srv.url}/rigs/{rig_id}/calibration").json()["version"] == 2
        finally:
            srv.stop()


# ----- 7a: a DELETE racing uploads leaves no folder behind ---------------------------------------


def test_d7_delete_racing_uploads_leaves_no_empty_rig_folder(tmp_path: Path) -> None:
    """Six clients upload to a rig without pause until it is deleted under them (at a random point,
    so payloads are being written while its folder is removed): no folder of a deleted rig is left.
    Before the fix an upload that lost the race left ``rigs/<id>/batches/`` behind."""
    srv = Server(tmp_path / "data", env={"GMAC_QUEUE_LENGTH": "1000"}).start()
    cams = [
        {**c, "width": 160, "height": 120, "K": [[125.0, 0, 79.5], [0, 125.0, 59.5], [0, 0, 1]]} for c in CAMS
    ]
    rng = random.Random(7)
    deleted = []
    try:
        with httpx.Client(timeout=120) as http:
            for r in range(12):
                rig_id = http.post(srv.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
                codes: list[int] = []

                def uploads(seed: int, rig_id: str = rig_id, codes: list[int] = codes) -> None:
                    images = {c["id"]: png(noise(seed + k, 160, 120)) for k, c in enumerate(CAMS)}
                    while True:
                        code = post(srv.url, rig_id, {"t": 0.0}, images).status_code
                        codes.append(code)
                        if code != 202:
                            return

                threads = [threading.Thread(target=uploads, args=(100 * r + 10 * k,)) for k in range(6)]
                for t in threads:
                    t.start()
                until(lambda codes=codes: 202 in codes, 300, "a first upload stored")
                time.sleep(rng.uniform(0.0, 0.3))
                assert http.delete(f"{srv.url}/rigs/{rig_id}").status_code == 204
                for t in threads:
                    t.join()
                assert set(codes) <= {202, 404} and 202 in codes, sorted(set(codes))
                deleted.append(rig_id)
        time.sleep(1.5)  # any worker of a deleted rig notices and exits
        rigs = srv.data_dir / "rigs"
        left = {
            r: sorted(str(p.relative_to(rigs)) for p in (rigs / r).rglob("*"))
            for r in deleted
            if (rigs / r).exists()
        }
        assert left == {}, left
    finally:
        srv.stop()
