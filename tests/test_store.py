"""The store on SQLAlchemy and Alembic: a data directory made by the release before them (commit
3773051, ``tests/fixtures/datadir_v2.tar.gz``, made by ``tests/fixtures/make_datadir_v2.py``)
upgraded in place by the real server, keeping its rigs, batches, calibrations, events, keys and
audit, and going on with the next batch from its stored records; the tables of a fresh and of an
upgraded database both what the code queries."""

from __future__ import annotations

import json
import sqlite3
import tarfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from gmac_client import Client

from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream
from service.store.schema import head_revision
from service.stores import open_store
from tests.servers import GMAC, Server

FIXTURE = Path(__file__).parent / "fixtures" / "datadir_v2.tar.gz"


def unpack(tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    with tarfile.open(FIXTURE) as tar:
        tar.extractall(tmp_path, filter="data")
    data = tmp_path / "data"
    return data, json.loads((data / "made-by.json").read_text())


def drift(store: Any) -> list[Any]:
    from service.store.schema import schema_drift

    with store.read() as conn:
        return schema_drift(conn)


def test_fresh_and_upgraded_databases_have_the_tables_the_code_queries(tmp_path: Path) -> None:
    fresh = open_store(tmp_path / "fresh")
    data, _ = unpack(tmp_path)
    with sqlite3.connect(data / "gmac.sqlite3") as db:
        assert db.execute("PRAGMA user_version").fetchone()[0] == 2  # the old release's version
        assert "alembic_version" not in {r[0] for r in db.execute("SELECT name FROM sqlite_master")}
    old = open_store(data)
    try:
        assert fresh.revision == old.revision == head_revision()
        assert drift(fresh) == [] and drift(old) == []
        assert open_store(data).migrate() == head_revision()  # a second open changes nothing
    finally:
        fresh.close()
        old.close()


@pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")
def test_a_data_dir_of_the_last_release_is_upgraded_in_place_by_the_server(tmp_path: Path) -> None:
    data, made = unpack(tmp_path)
    rig_id, idle_id = made["rigs"]
    srv = Server(data, api_key=made["admin_key"]).start()

    def get(path: str) -> Any:
        got = httpx.get(srv.url + path, headers={"X-API-Key": made["admin_key"]})
        assert got.status_code == 200, got.text
        return got.json()

    stream = SyntheticStream(SyntheticOptions(kind="bar", seed=3, n_frames=1, width=160, height=120))
    try:
        with Client(srv.url, api_key=made["admin_key"]) as client:
            rigs = {r.id: r for r in client.rigs()}
            assert set(rigs) == {rig_id, idle_id}
            assert (rigs[rig_id].applied, rigs[rig_id].version, rigs[idle_id].batches) == (2, 2, 0)
            old = get(f"/rigs/{rig_id}/batches")["batches"]
            assert [(b["index"], b["status"], b["attempts"]) for b in old] == [
                (0, "applied", 1),
                (1, "applied", 1),
            ]
            assert [h.version for h in client.history(rig_id)] == [1, 2]
            events = client.events(rig_id)
            assert [(e.id, e.type, e.camera, e.batch) for e in events] == [(1, "camera_moved", "c2", 1)]
            assert get(f"/rigs/{rig_id}/events?after=1")["events"] == []  # the old rowid: the cursor
            audit = get("/audit")["entries"]
            assert [a["action"] for a in audit[:3]] == ["rig.create", "batch.submit", "batch.submit"]
            # the next batch is solved on the engine rebuilt from the old release's records
            for k in range(2):  # the stream is drawn in order: these two are the fixture's
                stream.batch(k)
            frame, _ = stream.batch(2)
            scene = stream.scene()
            ack = client.submit_frames(
                rig_id,
                images={c: np.ascontiguousarray(frame.images[c][:, :, ::-1]) for c in scene.camera_ids},
                depths={c: frame.depths[c].astype(np.float32) for c in scene.camera_ids},
                t=2.0,
            )
            assert ack.index == 2
            cal = client.wait(rig_id, timeout=300)
            assert client.batch(rig_id, ack.batch_id).status == "applied"
            assert cal.version == 3 and cal.stats["batches"] == 3
            assert get(f"/rigs/{rig_id}/events?after=0")["events"][0]["id"] == 1
    finally:
        stream.close()
        srv.stop()
    with sqlite3.connect(data / "gmac.sqlite3") as db:
        assert db.execute("SELECT version_num FROM alembic_version").fetchone()[0] == head_revision()
        assert db.execute("SELECT COUNT(*) FROM keys").fetchone()[0] == 1
