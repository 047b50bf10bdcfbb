"""The service under load, through the real server (``gmac serve`` on 127.0.0.1) and the SDK.

    python benchmarks/service.py [--acks 60] [--rigs 4] [--batches 50] [--restart-batches 200] [--markdown]

1. acknowledgement latency of one 6-camera 640x480 batch (PNG colour + float32 depth), timed from
   the request to the 202 (the payload is encoded beforehand), on an idle server;
2. calibration read latency while the rig's worker solves (GET /rigs/{id}/calibration in a loop
   while batches are being folded in);
3. throughput: ``--rigs`` rigs fed by as many concurrent clients (threads), ``--batches`` each,
   every acknowledged batch folded in, no error;
4. restart: a data directory holding ``--restart-batches`` stored batches, the server killed
   (SIGKILL) and started again; time until /healthz answers, until a calibration read answers,
   and until the rig's worker has rebuilt its engine and folds in a new batch;
5. idle memory: ``--idle-rigs`` rigs (3 cameras, 320x240) that have each taken a batch, then left
   alone: the resident memory of the server and every process it started, once the idle workers
   have exited (``GMAC_WORKER_IDLE_S=5`` here) -- and that a new batch brings a worker back.

``--only idle`` runs section 5 alone, ``--only latency`` sections 1 and 2.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from gmac_client import Client
from gmac_client.encoding import encode_batch

from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for service
from service.launcher import Server


def pct(xs: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def frames(kind: str, n: int, seed: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]], str]:
    """``n`` distinct synthetic captures (RGB images, float32 depths) and the rig's cameras."""
    scene = make_rig(SyntheticOptions(kind=kind, seed=seed, n_frames=n))  # type: ignore[arg-type]
    cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]
    out = []
    for k, f in enumerate(scene.frames):
        out.append(
            {
                "images": {c: np.ascontiguousarray(f.images[c][:, :, ::-1]) for c in scene.camera_ids},
                "depths": {c: f.depths[c].astype(np.float32) for c in scene.camera_ids},
                "t": float(k),
            }
        )
    return out, cams, scene.reference


def post_encoded(http: httpx.Client, url: str, rig_id: str, batch: dict[str, Any], rig: Any) -> float:
    """Encode the multipart body outside the timer, then time one upload to its acknowledgement."""
    meta, files = encode_batch(rig.cameras, batch["images"], batch["depths"], batch["t"], None)
    req = http.build_request(
        "POST", f"{url}/rigs/{rig_id}/batches", data={"meta": json.dumps(meta)}, files=files
    )
    req.read()  # the body, encoded now
    t0 = time.perf_counter()
    r = http.send(req)
    dt = time.perf_counter() - t0
    if r.status_code != 202:
        raise RuntimeError(f"upload: {r.status_code} {r.text}")
    return dt


def tree_rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and all its descendants (MB)."""
    parents: dict[int, int] = {}
    rss: dict[int, int] = {}
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":", 1) for line in status.read_text().splitlines() if ":" in line)
        except OSError:
            continue
        p = int(status.parent.name)
        parents[p] = int(fields["PPid"])
        rss[p] = int(fields.get("VmRSS", "0 kB").split()[0])
    tree, grew = {pid}, True
    while grew:
        more = {p for p, pp in parents.items() if pp in tree} - tree
        grew = bool(more)
        tree |= more
    return sum(rss.get(p, 0) for p in tree) / 1024


def idle_memory(root: Path, n_rigs: int) -> list[tuple[str, str, str]]:
    """Section 5 (see the module docstring)."""
    scene = make_rig(SyntheticOptions(kind="bar", seed=7, n_frames=2, width=320, height=240, fx=262.5))
    cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]
    batches = [
        {"images": {c: f.images[c] for c in scene.camera_ids}, "t": float(k), "color_order": "bgr"}
        for k, f in enumerate(scene.frames)
    ]
    srv = Server(root / "data", env={"GMAC_WORKER_IDLE_S": "5"}).start()
    rows = []
    try:
        assert srv.proc is not None
        with Client(srv.url, retries=100) as client, httpx.Client(timeout=30) as http:

            def workers() -> float:
                for line in http.get(srv.url + "/metrics").text.splitlines():
                    if line.startswith("gmac_workers "):
                        return float(line.split()[1])
                return float("nan")

            rigs = []
            busy = 0.0
            for _ in range(n_rigs):
                rig = client.create_rig(cameras=cams, reference=scene.reference)
                client.submit_frames(rig.id, **batches[0])
                client.wait(rig.id, timeout=600)
                busy = max(busy, tree_rss_mb(srv.proc.pid))
                rigs.append(rig.id)
            while workers() > 0:
                time.sleep(0.5)
            idle = tree_rss_mb(srv.proc.pid)
            client.submit_frames(rigs[0], **batches[1])
            cal = client.wait(rigs[0], timeout=600)
        what = f"{n_rigs} rigs, one batch each, then idle: memory of the server tree (MB)"
        rows.append((what, f"{idle:.0f}", "< 400"))
        rows.append(("... highest while they took their batches (MB)", f"{busy:.0f}", ""))
        rows.append(("... a new batch after the idle exit: folded in, version", str(cal.version), "2"))
    finally:
        srv.stop()
    return rows


def table(rows: list[tuple[str, str, str]], markdown: bool) -> str:
    head = ("quantity", "value", "target")
    if markdown:
        return "\n".join(
            ["| " + " | ".join(head) + " |", "|:---|---:|:---|"] + ["| " + " | ".join(r) + " |" for r in rows]
        )
    w = [max(len(r[k]) for r in [head, *rows]) for k in range(3)]
    return "\n".join(f"{r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]}" for r in [head, *rows])


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--acks", type=int, default=60)
    p.add_argument("--rigs", type=int, default=4)
    p.add_argument("--batches", type=int, default=50)
    p.add_argument("--restart-batches", type=int, default=200)
    p.add_argument("--idle-rigs", type=int, default=20)
    p.add_argument("--only", choices=("idle", "latency"), default=None)
    p.add_argument("--markdown", action="store_true")
    args = p.parse_args(argv)
    print(
        f"GMAC service benchmark -- {time.strftime('%Y-%m-%d %H:%M')} -- {platform.machine()}, "
        f"{os.cpu_count()} CPUs -- command: {shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])}\n"
    )
    rows: list[tuple[str, str, str]] = []
    if args.only == "idle":
        with tempfile.TemporaryDirectory(prefix="gmac-bench-") as tmp:
            rows += idle_memory(Path(tmp), args.idle_rigs)
        print(table(rows, args.markdown))
        return 0
    pool, cams, ref = frames("inward", 8, 100)
    with tempfile.TemporaryDirectory(prefix="gmac-bench-") as tmp:
        # 1 + 2: acknowledgements on an idle server, then reads while solving
        srv = Server(Path(tmp) / "a" / "data").start()
        try:
            with Client(srv.url) as client, httpx.Client(timeout=60) as http:
                rig = client.create_rig(cameras=cams, reference=ref, prior="scene")
                # the first batch carries the scene prior (a still rig: the truth, perturbed)
                scene = make_rig(SyntheticOptions(kind="inward", seed=100, n_frames=1))
                assert scene.priors is not None
                client.submit_frames(rig.id, **pool[0], priors=scene.priors)
                client.wait(rig.id, timeout=300)
                acks = []
                for k in range(args.acks):
                    acks.append(post_encoded(http, srv.url, rig.id, pool[k % len(pool)], rig))
                    client.wait(rig.id, timeout=300)  # idle server for the next one
                rows.append(("ack latency, median (ms)", f"{1000 * pct(acks, 50):.1f}", ""))
                rows.append(("ack latency, p99 (ms)", f"{1000 * pct(acks, 99):.1f}", "< 100"))
                # reads while the workers solve: a second rig bootstraps (the longest solve) and
                # the first folds in a burst of batches
                other = client.create_rig(cameras=cams, reference=ref, prior="features")
                client.submit_frames(other.id, **pool[1])
                for k in range(30):
                    client.submit_frames(rig.id, **pool[k % len(pool)])
                reads = []
                while True:
                    info = client.rig(rig.id)
                    if info.applied + info.failed >= info.batches and client.rig(other.id).version >= 1:
                        break
                    for _ in range(10):
                        t0 = time.perf_counter()
                        r = http.get(f"{srv.url}/rigs/{rig.id}/calibration")
                        reads.append(time.perf_counter() - t0)
                        assert r.status_code == 200
                        time.sleep(0.003)
                client.wait(rig.id, timeout=300)
                rows.append(
                    (
                        f"calibration read while solving, p50 (ms, {len(reads)} reads)",
                        f"{1000 * pct(reads, 50):.1f}",
                        "",
                    )
                )
                rows.append(
                    ("calibration read while solving, p99 (ms)", f"{1000 * pct(reads, 99):.1f}", "< 20")
                )
        finally:
            srv.stop()
        if args.only == "latency":
            print(table(rows, args.markdown))
            return 0
        # 3: concurrent rigs
        srv = Server(Path(tmp) / "b" / "data").start()
        errors: list[str] = []
        done: list[int] = []
        try:
            t0 = time.perf_counter()

            def feed(r: int) -> None:
                try:
                    with Client(srv.url, retries=100) as client:
                        rig = client.create_rig(cameras=cams, reference=ref, prior="features")
                        for k in range(args.batches):
                            client.submit_frames(rig.id, **pool[(k + r) % len(pool)])
                        cal = client.wait(rig.id, timeout=1800)
                        if cal.model_dump()["stats"]["batches"] != args.batches:
                            errors.append(
                                f"rig {r}: {cal.model_dump()['stats']['batches']} batches folded in"
                            )
                        done.append(args.batches)
                except Exception as exc:  # a measurement: count it, do not stop
                    errors.append(f"rig {r}: {exc}")

            threads = [threading.Thread(target=feed, args=(r,)) for r in range(args.rigs)]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            wall = time.perf_counter() - t0
        finally:
            srv.stop()
        rows.append(
            (f"{args.rigs} rigs x {args.batches} batches, concurrent clients: errors", str(len(errors)), "0")
        )
        rows.append(("... wall time (s)", f"{wall:.1f}", ""))
        rows.append(("... batches folded in per second", f"{sum(done) / wall:.2f}", ""))
        for e in errors[:5]:
            print("error:", e, file=sys.stderr)
        # 4: restart with many stored batches
        data = Path(tmp) / "c" / "data"
        srv = Server(data).start()
        try:
            with Client(srv.url, retries=100) as client:
                rig = client.create_rig(cameras=cams, reference=ref, prior="scene")
                client.submit_frames(rig.id, **pool[0], priors=scene.priors)
                for k in range(1, args.restart_batches):
                    client.submit_frames(rig.id, **pool[k % len(pool)])
                client.wait(rig.id, timeout=3600)
        finally:
            srv.kill()
        srv2 = Server(data)
        t0 = time.perf_counter()
        srv2.start()
        t_health = time.perf_counter() - t0
        try:
            with Client(srv2.url) as client:
                client.calibration(rig.id)
                t_read = time.perf_counter() - t0
                client.submit_frames(rig.id, **pool[1])
                cal = client.wait(rig.id, timeout=600)
                t_fold = time.perf_counter() - t0
        finally:
            srv2.stop()
        rows.append(
            (
                f"restart with {args.restart_batches} stored batches: /healthz answers (s)",
                f"{t_health:.2f}",
                "< 10",
            )
        )
        rows.append(("... first calibration read (s)", f"{t_read:.2f}", ""))
        rows.append(("... engine rebuilt and a new batch folded in (s)", f"{t_fold:.2f}", ""))
        rows.append(
            (
                "... batches counted after the restart",
                str(cal.model_dump()["stats"]["batches"]),
                str(args.restart_batches + 1),
            )
        )
        rows += idle_memory(Path(tmp) / "d", args.idle_rigs)
    print(table(rows, args.markdown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
