"""Cluster mode's throughput: rigs x batches through 1, 2 and 3 Ray nodes on this machine.

    python benchmarks/cluster.py [--rigs 4] [--batches 10] [--nodes 1,2,3] [--markdown]

For each node count: a real PostgreSQL server (a fresh database), a Ray cluster on 127.0.0.1
(``ray.cluster_utils.Cluster``: a head that schedules nothing, and N worker nodes of one CPU each,
each node's processes pinned to one core of this machine with ``sched_setaffinity``: node k gets
core k mod cores, so a third node on a 2-core machine shares a core), one ``gmac serve --workers
ray`` API process (unpinned, beside PostgreSQL), and ``--rigs`` rigs (6 cameras, 640x480, an
outward ring). Each rig's first batch (the bootstrap solve) is applied untimed; then the other
batches, encoded beforehand, are sent by one thread per rig. Reported: the workers' own seconds
per batch (``stats.seconds``), the wall time from the first upload to the last batch applied, the
throughput (batches/s), the speed-up over one node, and the database work per batch
(transactions committed and rows written, from ``pg_stat_database``).

Numerical libraries are held to one thread (OMP/OpenBLAS/MKL), so one node is one core's work.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # every Ray process on 127.0.0.1 only

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from gmac_client import Client  # noqa: E402
from gmac_client.encoding import encode_batch  # noqa: E402

from service.launcher import Server  # noqa: E402
from service.testing.pg import Postgres  # noqa: E402


def stream(n: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

    scene = make_rig(SyntheticOptions(kind="outward", seed=5, n_frames=n))
    cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]
    batches = [
        {
            "images": {c: np.ascontiguousarray(f.images[c][:, :, ::-1]) for c in scene.camera_ids},
            "depths": {c: f.depths[c].astype(np.float32) for c in scene.camera_ids},
            "t": float(k),
        }
        for k, f in enumerate(scene.frames)
    ]
    return cams, batches


def db_work(url: str) -> tuple[int, int]:
    import psycopg

    with psycopg.connect(url, autocommit=True) as db:
        db.execute("SELECT pg_stat_clear_snapshot()")
        row = db.execute(
            "SELECT xact_commit, tup_inserted + tup_updated + tup_deleted FROM pg_stat_database "
            "WHERE datname = current_database()"
        ).fetchone()
    assert row is not None
    return int(row[0]), int(row[1])


def run(nodes: int, rigs: int, cams: list[dict[str, Any]], batches: list[dict[str, Any]]) -> dict[str, Any]:
    from ray.cluster_utils import Cluster

    cores = sorted(os.sched_getaffinity(0))
    pg = Postgres().start()
    url = pg.create_db(f"bench{nodes}")
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    mine = os.sched_getaffinity(0)
    try:
        for k in range(nodes):
            os.sched_setaffinity(0, {cores[k % len(cores)]})  # the node's raylet and workers inherit it
            cluster.add_node(num_cpus=1)
        os.sched_setaffinity(0, mine)
        cluster.wait_for_nodes()
        root = Path(tempfile.mkdtemp(prefix="gmac-bench-cluster-"))
        env = {
            "GMAC_STORE": url,
            "GMAC_BLOBS": str(root / "blobs"),
            "GMAC_WORKERS": "ray",
            "GMAC_RAY_ADDRESS": cluster.address,
            # every rig's actor placed at once: ceil(rigs / nodes) actors share a node's one CPU
            "GMAC_RAY_CPUS": f"{1 / math.ceil(rigs / nodes):.4f}",
            "GMAC_QUEUE_LENGTH": str(len(batches) + 1),
        }
        srv = Server(root / "data", env=env).start(timeout=120)
        try:
            with Client(srv.url, timeout=60) as client:
                made = [client.create_rig(cameras=cams, reference="c0") for _ in range(rigs)]
                ids = [r.id for r in made]
                # warm: every rig's actor made and its first batch (the bootstrap solve) applied
                for rig in ids:
                    client.submit_frames(rig, **batches[0])
                for rig in ids:
                    client.wait(rig, timeout=600)
                # the timed batches encoded beforehand and sent by one thread per rig, so the
                # clients are not what limits the throughput
                encoded = [
                    encode_batch(made[0].cameras, b["images"], b["depths"], b["t"], None) for b in batches[1:]
                ]

                def feed(rig: str) -> None:
                    with httpx.Client(timeout=60) as http:
                        for meta, files in encoded:
                            r = http.post(
                                f"{srv.url}/rigs/{rig}/batches", data={"meta": json.dumps(meta)}, files=files
                            )
                            assert r.status_code == 202, r.text

                tx0, rows0 = db_work(url)
                t0 = time.perf_counter()
                with ThreadPoolExecutor(rigs) as pool:
                    list(pool.map(feed, ids))
                sent = time.perf_counter() - t0
                for rig in ids:
                    client.wait(rig, timeout=1200)
                wall = time.perf_counter() - t0
                tx1, rows1 = db_work(url)
                seconds = [
                    s["stats"]["seconds"]
                    for rig in ids
                    for s in httpx.get(f"{srv.url}/rigs/{rig}/batches", timeout=30).json()["batches"]
                    if s["index"] > 0 and s["stats"] and s["status"] == "applied"
                ]
        finally:
            srv.stop()
        n = rigs * (len(batches) - 1)
        assert len(seconds) == n, (len(seconds), n)
        return {
            "nodes": nodes,
            "rigs": rigs,
            "batches": n,
            "wall_s": wall,
            "sent_s": sent,
            "throughput": n / wall,
            "batch_s_mean": float(np.mean(seconds)),
            "batch_s_p90": float(np.percentile(seconds, 90)),
            "db_tx_per_batch": (tx1 - tx0) / n,
            "db_rows_per_batch": (rows1 - rows0) / n,
        }
    finally:
        os.sched_setaffinity(0, mine)
        cluster.shutdown()
        pg.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rigs", type=int, default=4)
    ap.add_argument("--batches", type=int, default=10, help="per rig, the first one (bootstrap) not timed")
    ap.add_argument("--nodes", default="1,2,3")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    cams, batches = stream(args.batches)
    results = [run(int(n), args.rigs, cams, batches) for n in args.nodes.split(",")]
    base = results[0]["throughput"]
    for r in results:
        r["speedup"] = r["throughput"] / base
    if args.markdown:
        print(
            "| Ray nodes (1 core each) | batches | wall s | batches/s | speed-up | s/batch mean (p90) | "
            "DB commits/batch | DB rows/batch |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for r in results:
            print(
                f"| {r['nodes']} | {r['batches']} | {r['wall_s']:.1f} | {r['throughput']:.2f} | "
                f"{r['speedup']:.2f}x | {r['batch_s_mean']:.2f} ({r['batch_s_p90']:.2f}) | "
                f"{r['db_tx_per_batch']:.1f} | {r['db_rows_per_batch']:.1f} |"
            )
    else:
        print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
