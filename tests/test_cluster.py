"""Cluster mode against real parts: a real PostgreSQL server (initdb in a temporary folder, run as
an unprivileged user), the service suite's core tests on it, and a real multi-node Ray cluster on
127.0.0.1 (``ray.cluster_utils.Cluster``) with rigs as actors: a node holding actors removed
mid-stream, an API replica killed, two replicas taking one rig's batches.

Skips, with the reason, where psycopg, the PostgreSQL binaries or Ray are absent (``make test``
installs the ``cluster`` extra)."""

from __future__ import annotations

import importlib
import os
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.testing.pg import Postgres, why_no_postgres
from tests.servers import GMAC, Server

NO_PG = why_no_postgres()
pytestmark = [
    pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed"),
    pytest.mark.skipif(NO_PG is not None, reason=str(NO_PG)),
]
# every Ray node, driver and API process on the loopback address only (Ray otherwise takes the
# machine's own address); read when ray is imported, and inherited by the servers' environment
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
try:
    import ray  # noqa: F401

    NO_RAY: str | None = None
except ImportError:
    NO_RAY = "ray not installed (pip install 'gmac[cluster]')"


@pytest.fixture(scope="module")
def postgres() -> Iterator[Postgres]:
    pg = Postgres().start()
    yield pg
    pg.stop()


def fresh_db(pg: Postgres) -> str:
    return pg.create_db("t_" + uuid.uuid4().hex[:12])


# ----- the store ----------------------------------------------------------------------------------


def test_postgresql_store_has_the_sqlite_schema_revision_and_migrations(
    postgres: Postgres, tmp_path: Path
) -> None:
    from sqlalchemy.dialects import postgresql, sqlite

    from service.store.queue import claim_statement
    from service.store.schema import head_revision
    from service.stores import open_store

    store = open_store(fresh_db(postgres), tmp_path / "blobs")
    try:
        assert store.schema_revision() == head_revision() == store.revision
        assert store.migrate() == head_revision()  # idempotent
        assert schema_drift(store) == []  # the tables are the ones SQLAlchemy queries
        # the queue's head is claimed without waiting on a row another transaction holds
        claim = claim_statement("b")
        assert "FOR UPDATE SKIP LOCKED" in str(claim.compile(dialect=postgresql.dialect()))
        assert "FOR UPDATE" not in str(claim.compile(dialect=sqlite.dialect()))
        rig = store.create_rig({"cameras": [], "reference": "c0", "prior": "none"}, "r")
        a, new_a = store.add_batch(rig, 0.0, {"t": 0.0}, {"x": b"1"}, "k", 4)
        b, new_b = store.add_batch(rig, 0.0, {"t": 0.0}, {"x": b"1"}, "k", 4)
        assert new_a and not new_b and a == b and store.read_payload(rig, a["batch_id"]) == {"x": b"1"}
        with store.lease(rig) as held, store.lease(rig, give_up=lambda: True) as second:
            assert held and not second  # one worker per rig
        assert store.delete_rig(rig) and not list(store.blobs.list(f"rigs/{rig}"))
    finally:
        store.close()


def schema_drift(store: Any) -> list[Any]:
    from service.store.schema import schema_drift

    with store.read() as conn:
        return schema_drift(conn)


def test_fsspec_blobs_round_trip(tmp_path: Path) -> None:
    pytest.importorskip("fsspec", reason="fsspec not installed (pip install 'gmac[cluster]')")
    from service.blobs import FsspecBlobs, open_blobs

    for url in ("memory://gmac-test", f"file://{tmp_path}/fs"):
        blobs = open_blobs(url) if url.startswith("memory") else FsspecBlobs(url)
        blobs.put("rigs/r1/batches/b.payload", b"abc")
        assert blobs.get("rigs/r1/batches/b.payload") == b"abc"
        assert [k for k, _ in blobs.list("rigs")] == ["rigs/r1/batches/b.payload"]
        blobs.delete_prefix("rigs/r1")
        assert list(blobs.list("rigs")) == []
        with pytest.raises(FileNotFoundError):
            blobs.get("rigs/r1/batches/b.payload")


# the service suite's core tests, run again with GMAC_STORE pointing at PostgreSQL (their SQLite
# runs are the modules themselves)
SUITE = [
    ("tests.test_service_e2e", "test_synthetic_stream_through_the_sdk", "server"),
    ("tests.test_service_e2e", "test_kill_9_mid_stream_loses_no_acknowledged_batch", "tmp_path"),
    ("tests.test_service_inputs", "test_idempotent_retries_store_once", "server,tmp_path"),
    (
        "tests.test_service_operations",
        "test_replays_retention_pagination_idle_workers_and_access_logs",
        "tmp_path",
    ),
    (
        "tests.test_service_defects",
        "test_d3_a_corrupt_record_fails_the_batch_within_3_attempts_with_the_error",
        "tmp_path",
    ),
    ("tests.test_service_defects", "test_d5_a_worker_write_error_is_retried_not_failed", "tmp_path"),
    ("tests.test_service_tenancy", "test_no_keys_is_open_until_the_first_key_is_made", "tmp_path"),
]


@pytest.mark.parametrize(("module", "name", "args"), SUITE, ids=[s[1] for s in SUITE])
def test_service_suite_on_postgresql(
    module: str, name: str, args: str, postgres: Postgres, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("GMAC_STORE", fresh_db(postgres))
    test: Callable[..., None] = getattr(importlib.import_module(module), name)
    if args == "tmp_path":
        test(tmp_path)
        return
    srv = Server(tmp_path / "data").start()
    try:
        ready = srv_json(srv, "/readyz")
        assert ready["checks"]["store"] == "writable" and "data_dir_lock" not in ready["checks"]
        test(srv, tmp_path) if "tmp_path" in args else test(srv)
    finally:
        srv.stop()


def srv_json(srv: Server, path: str) -> Any:
    import httpx

    return httpx.get(srv.url + path, timeout=120).json()


# ----- Ray ----------------------------------------------------------------------------------------

N_NODES = 3


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[Any]:
    if NO_RAY is not None:
        pytest.skip(NO_RAY)
    import ray
    from ray.cluster_utils import Cluster

    # the head schedules nothing: every rig's actor lives on a worker node that can be removed
    # a dead node is declared after 3 missed 1 s health checks (Ray's default: 5 x 3 s)
    health = {"health_check_period_ms": 1000, "health_check_failure_threshold": 3}
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "_system_config": health})
    for _ in range(N_NODES):
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, namespace="gmac", log_to_driver=False)
    yield cluster
    ray.shutdown()
    cluster.shutdown()


def rig_stream(n: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

    scene = make_rig(SyntheticOptions(kind="outward", seed=5, n_frames=n, width=320, height=240, fx=262.5))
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


def replicas(n: int, store: str, address: str, root: Path) -> list[Server]:
    env = {
        "GMAC_STORE": store,
        "GMAC_BLOBS": str(root / "blobs"),
        "GMAC_WORKERS": "ray",
        "GMAC_RAY_ADDRESS": address,
        "GMAC_RAY_CPUS": "0.25",
        "GMAC_WORKER_IDLE_S": "30",
    }
    return [Server(root / f"api{k}", env=env).start(timeout=300) for k in range(n)]


def actor_node(rig_id: str) -> str:
    import ray

    actor = ray.get_actor(f"rig-{rig_id}", namespace="gmac")
    node: str = ray.get(actor.where.remote(), timeout=600)["node"]
    return node


def until_version(client: Any, rig_id: str, version: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while client.rig(rig_id).version < version:
        assert time.monotonic() < deadline, f"rig {rig_id}: version {version} not reached in {timeout} s"
        time.sleep(0.2)


def check_exactly_once(store_url: str, rig_id: str, acked: list[Any]) -> None:
    """Every acknowledged batch applied once, in index order: one record version per batch, equal to
    its index; the calibration's history is 1..n without a gap or a repeat; the engine saw n."""
    import psycopg

    with psycopg.connect(store_url) as db:
        rows = db.execute(
            "SELECT id, idx, status, record_version FROM batches WHERE rig_id = %s ORDER BY idx", (rig_id,)
        ).fetchall()
        versions = [
            r[0]
            for r in db.execute(
                "SELECT version FROM calibrations WHERE rig_id = %s ORDER BY version", (rig_id,)
            ).fetchall()
        ]
        last = db.execute(
            "SELECT doc::json->'stats'->>'batches' FROM calibrations WHERE rig_id = %s "
            "ORDER BY version DESC LIMIT 1",
            (rig_id,),
        ).fetchone()
    assert [r[0] for r in rows] == [a.batch_id for a in sorted(acked, key=lambda a: a.index)]
    assert [r[2] for r in rows] == ["applied"] * len(acked), rows
    assert [r[3] for r in rows] == [r[1] for r in rows] == list(range(len(acked)))
    assert versions == list(range(1, len(acked) + 1))
    assert last is not None and int(last[0]) == len(acked)


def test_a_node_removed_mid_stream_and_an_api_replica_killed_lose_and_repeat_nothing(
    ray_cluster: Any, postgres: Postgres, tmp_path: Path
) -> None:
    """3 rigs x 6 batches through two API replicas (alternating per batch, so each rig's batches
    arrive through both): after 2 batches per rig, the node holding the first rig's actor is
    removed; after 4, replica A is killed -9 and the clients carry on against B."""
    from gmac_client import Client

    store = fresh_db(postgres)
    a, b = replicas(2, store, ray_cluster.address, tmp_path)
    cams, batches = rig_stream(6)
    acked: dict[str, list[Any]] = {}
    recovery_s = None
    try:
        with Client(a.url) as ca, Client(b.url) as cb:
            rigs = [ca.create_rig(cameras=cams, reference="c0").id for _ in range(3)]
            acked = {r: [] for r in rigs}
            clients = [ca, cb]
            for k, batch in enumerate(batches):
                if k == 2:
                    until_version(cb, rigs[0], 2, 600)
                    victim = actor_node(rigs[0])
                    node = next(n for n in ray_cluster.worker_nodes if n.node_id == victim)
                    ray_cluster.remove_node(node, allow_graceful=False)
                    removed_at = time.monotonic()
                    ray_cluster.add_node(num_cpus=1)  # the fleet heals
                if k == 4:
                    a.kill()
                    clients = [cb]
                for j, rig in enumerate(rigs):
                    client = clients[(k + j) % len(clients)]
                    acked[rig].append(client.submit_frames(rig, **batch))
                if k == 2:
                    until_version(cb, rigs[0], 3, 600)
                    recovery_s = time.monotonic() - removed_at
                    assert actor_node(rigs[0]) != victim  # rebuilt elsewhere from the records
            for rig in rigs:
                until_version(cb, rig, len(batches), 900)
        for rig in rigs:
            assert [x.index for x in acked[rig]] == list(range(len(batches)))  # order across replicas
            check_exactly_once(store, rig, acked[rig])
        # a hang guard, not the 15 s target: speed is measured on a quiet machine, and on a
        # loaded one Ray's heartbeats alone took 28 s to declare the node dead
        assert recovery_s is not None and recovery_s < 300, recovery_s
        print(f"\nrig whose node went: its next batch applied {recovery_s:.1f} s after the removal")
    finally:
        for srv in (a, b):
            srv.stop()


def test_two_replicas_racing_one_rig_keep_its_order(
    ray_cluster: Any, postgres: Postgres, tmp_path: Path
) -> None:
    """Two API replicas take batches for one rig at the same time (threads): the indexes are
    distinct and gapless, every batch is applied once in index order, and an idle actor is
    released then made again on demand."""
    from concurrent.futures import ThreadPoolExecutor

    import ray
    from gmac_client import Client

    store = fresh_db(postgres)
    servers = replicas(2, store, ray_cluster.address, tmp_path)
    cams, batches = rig_stream(4)
    try:
        with Client(servers[0].url) as c0, Client(servers[1].url) as c1:
            rig = c0.create_rig(cameras=cams, reference="c0").id

            def send(k: int) -> Any:
                return (c0 if k % 2 else c1).submit_frames(rig, **batches[k])

            with ThreadPoolExecutor(2) as pool:
                acked = list(pool.map(send, range(len(batches))))
            assert sorted(x.index for x in acked) == list(range(len(batches)))
            until_version(c0, rig, len(batches), 900)
            check_exactly_once(store, rig, acked)
            # the rig's actor is released when idle, and comes back for the next batch
            ray.kill(ray.get_actor(f"rig-{rig}", namespace="gmac"), no_restart=True)
            more = c1.submit_frames(rig, **batches[0])
            until_version(c1, rig, len(batches) + 1, 600)
            assert c1.batch(rig, more.batch_id).status == "applied"
    finally:
        for srv in servers:
            srv.stop()
